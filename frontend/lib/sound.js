// @ts-check
// The alert sound for a robot asking for help: a WebAudio beep (no file to download).
// Browsers start audio only after the person has touched the page, so the context is made
// (or resumed) on the first touch; a beep before that is skipped, the badge still shows.

const BEEP_HZ = [880, 660, 880]; // three tones, ~0.6 s in all: heard over a tractor idling
const TONE_S = 0.18;
const GAP_S = 0.03;
const VOLUME = 0.25;

/** @type {AudioContext | null} */
let ctx = null;

function unlock() {
  try {
    ctx = ctx ?? new AudioContext();
    if (ctx.state === "suspended") ctx.resume().catch(() => {});
  } catch {
    ctx = null; // no audio on this device: the badge is the alert
  }
}
addEventListener("pointerdown", unlock, { capture: true, passive: true });
addEventListener("keydown", unlock, { capture: true, passive: true });

/** Beep now, if this tab may play sound. @returns {boolean} whether it played */
export function beep() {
  if (!ctx || ctx.state !== "running") return false;
  let t = ctx.currentTime + 0.01;
  for (const hz of BEEP_HZ) {
    const osc = ctx.createOscillator();
    const gain = ctx.createGain();
    osc.type = "square";
    osc.frequency.value = hz;
    gain.gain.setValueAtTime(VOLUME, t);
    gain.gain.exponentialRampToValueAtTime(0.001, t + TONE_S);
    osc.connect(gain).connect(ctx.destination);
    osc.start(t);
    osc.stop(t + TONE_S);
    t += TONE_S + GAP_S;
  }
  return true;
}
