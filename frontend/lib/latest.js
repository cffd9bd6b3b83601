// @ts-check
// Throttled "latest wins" calls: while a person drags a line, each move asks the server
// again, but at most one request is in flight and a new one starts no sooner than
// `intervalMs` after the last began; moves in between are folded into the newest. An
// answer is handed on only if no request was sent after its own (an older one would
// replace fresher values on screen): during a drag the answers keep coming, each a little
// behind the finger, and the last is that of the lines where the finger let go.
//
//   const preview = latestOnly((body) => post("/labels/preview", body), 100);
//   preview.push(body, (result) => show(result), (err) => showRefusal(err));
//   preview.cancel();  // the frame changed: nothing pending is sent, no answer on the way shown

/**
 * @template T, R
 * @param {(value: T) => Promise<R>} call
 * @param {number} intervalMs
 */
export function latestOnly(call, intervalMs) {
  /** @type {{value: T, ok: (r: R) => void, fail: (e: unknown) => void} | null} */
  let pending = null;
  let inFlight = false;
  let lastStartMs = -Infinity;
  let generation = 0; // bumped by each start and each cancel: only the newest is shown
  let started = 0;
  /** @type {ReturnType<typeof setTimeout> | undefined} */
  let timer;
  let stopped = false;

  function pump() {
    if (stopped || inFlight || timer !== undefined || !pending) return;
    const wait = lastStartMs + intervalMs - performance.now();
    if (wait > 0) {
      timer = setTimeout(() => {
        timer = undefined;
        pump();
      }, wait);
      return;
    }
    const job = pending;
    pending = null;
    inFlight = true;
    lastStartMs = performance.now();
    started++;
    const mine = ++generation;
    const newest = () => !stopped && mine === generation;
    call(job.value)
      .then(
        (r) => newest() && job.ok(r),
        (e) => newest() && job.fail(e),
      )
      .finally(() => {
        inFlight = false;
        pump();
      });
  }

  return {
    /** Ask for `value`; `ok` / `fail` run only if its answer is the newest.
     * @param {T} value @param {(r: R) => void} ok @param {(e: unknown) => void} fail */
    push(value, ok, fail) {
      pending = { value, ok, fail };
      pump();
    },
    /** Forget what is pending (e.g. the frame changed); answers still on the way are dropped. */
    cancel() {
      pending = null;
      generation++;
      clearTimeout(timer);
      timer = undefined;
    },
    /** For good: nothing more is sent or shown. */
    stop() {
      stopped = true;
      this.cancel();
    },
    /** Requests started so far. */
    get count() {
      return started;
    },
  };
}
