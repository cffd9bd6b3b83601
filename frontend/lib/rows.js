// @ts-check
// The row lines a camera pose implies: a port of the forward model of cropfollow/rows.py
// (annotation_from_pose, with cropfollow/camera.py's Camera.resized and CameraPose), for
// drawing the model's φ, d over a clip's frame and for the lines a person starts dragging
// from. The labels themselves are always computed by the server (POST /labels/preview,
// PUT …/label); nothing here turns lines into φ or d. Tested against the Python values in
// tests/frontend/test_labelling.py.
//
// Conventions (docs/ground-truthing.md): image x right, y down, (0, 0) the centre of the
// top-left pixel; camera X right, Y down, Z forward; row frame x forward, y left, z up.

/** @typedef {{fx: number, fy: number, cx: number, cy: number, width: number, height: number}} Camera */
/** @typedef {{height_m: number, roll_deg?: number, pitch_deg?: number, yaw_deg?: number}} Pose */
/** @typedef {[number, number]} Point */
/** @typedef {[Point, Point]} Segment */
/** @typedef {{image_size: [number, number], left_row: Segment, right_row: Segment,
 *   horizon: Segment | null, stalks: Segment[]}} Lines */

// cropfollow/rows.py: the forward model's constants (same names, same values)
const NEAR_DEPTH_M = 0.05; // a ground point nearer than this to the camera plane is not drawn
export const DEFAULT_STALK_HEIGHT_M = 1.2;
export const DEFAULT_STALK_DISTANCES_M = [1.0, 1.6, 2.4, 3.5, 5.0];
export const MIN_SEGMENT_PX = 6.0; // shorter visible pieces are not annotated
const ROW_BACK_M = -1.0e3; // rows reach behind the camera; near clipping keeps the front

const rad = (deg) => (deg * Math.PI) / 180;

/** @param {number} a */
function rotX(a) {
  const c = Math.cos(a), s = Math.sin(a);
  return [[1, 0, 0], [0, c, -s], [0, s, c]];
}
/** @param {number} a */
function rotY(a) {
  const c = Math.cos(a), s = Math.sin(a);
  return [[c, 0, s], [0, 1, 0], [-s, 0, c]];
}
/** @param {number} a */
function rotZ(a) {
  const c = Math.cos(a), s = Math.sin(a);
  return [[c, -s, 0], [s, c, 0], [0, 0, 1]];
}
/** @param {number[][]} a @param {number[][]} b */
function mul(a, b) {
  return a.map((row) => [0, 1, 2].map((j) => row[0] * b[0][j] + row[1] * b[1][j] + row[2] * b[2][j]));
}
/** @param {number[][]} m @param {number[]} v */
function apply(m, v) {
  return m.map((row) => row[0] * v[0] + row[1] * v[1] + row[2] * v[2]);
}
// row frame (x fwd, y left, z up) → camera axes before any rotation (X = -y, Y = -z, Z = x)
const CAMERA_AXES_FROM_ROW = [[0, -1, 0], [0, 0, -1], [1, 0, 0]];

/** The same camera after resizing its images (OpenCV's x' = (x + 0.5)·s − 0.5).
 * @param {Camera} cam @param {number} width @param {number} height @returns {Camera} */
export function resizedCamera(cam, width, height) {
  const sx = width / cam.width, sy = height / cam.height;
  return {
    fx: cam.fx * sx,
    fy: cam.fy * sy,
    cx: (cam.cx + 0.5) * sx - 0.5,
    cy: (cam.cy + 0.5) * sy - 0.5,
    width,
    height,
  };
}

/** R with v_C = R v_W: pitch down θ, roll α about the optical axis, yaw φ (CameraPose).
 * @param {Pose} pose */
function levelFromRow(pose) {
  return mul(rotY(rad(pose.yaw_deg ?? 0)), CAMERA_AXES_FROM_ROW);
}
/** @param {Pose} pose */
function cameraFromLevel(pose) {
  return mul(rotZ(-rad(pose.roll_deg ?? 0)), rotX(rad(pose.pitch_deg ?? 0)));
}

/** Gravity in the camera frame: (sin α cos θ, cos α cos θ, sin θ). @param {Pose} pose */
export function downInCamera(pose) {
  return apply(cameraFromLevel(pose), [0, 1, 0]);
}

/** The horizon (a x + b y + c = 0, (a, b) a unit vector) of the ground whose down direction
 * in the camera frame is `down`. @param {number[]} down @param {Camera} cam */
export function horizonFromGravity(down, cam) {
  // K⁻ᵀ · down
  const a = down[0] / cam.fx;
  const b = down[1] / cam.fy;
  const c = -cam.cx * a - cam.cy * b + down[2];
  const n = Math.hypot(a, b);
  if (n === 0) throw new Error("the line at infinity has no direction in the image");
  return [a / n, b / n, c / n];
}

/** Liang–Barsky clipping of a→b to the image area; null when it misses.
 * @param {number[]} a @param {number[]} b @param {Camera} cam @returns {Segment | null} */
function clipSegment(a, b, cam) {
  const lo = [-0.5, -0.5], hi = [cam.width - 0.5, cam.height - 0.5];
  const d = [b[0] - a[0], b[1] - a[1]];
  let t0 = 0, t1 = 1;
  for (const [p, q] of [
    [-d[0], a[0] - lo[0]],
    [d[0], hi[0] - a[0]],
    [-d[1], a[1] - lo[1]],
    [d[1], hi[1] - a[1]],
  ]) {
    if (p === 0) {
      if (q < 0) return null;
      continue;
    }
    const t = q / p;
    if (p < 0) t0 = Math.max(t0, t);
    else t1 = Math.min(t1, t);
    if (t0 > t1) return null;
  }
  const clamp = (v, i) => Math.min(Math.max(v, lo[i]), hi[i]);
  const s = [0, 1].map((i) => clamp(a[i] + t0 * d[i], i));
  const e = [0, 1].map((i) => clamp(a[i] + t1 * d[i], i));
  return [[s[0], s[1]], [e[0], e[1]]];
}

/** A row-frame segment projected, clipped to in front of the camera and to the image.
 * @param {Camera} cam @param {Pose} pose @param {number[]} pRow @param {number[]} qRow */
function projectSegment(cam, pose, pRow, qRow) {
  const r = mul(cameraFromLevel(pose), levelFromRow(pose));
  const toCam = (v) => apply(r, [v[0], v[1], v[2] - pose.height_m]);
  let p = toCam(pRow), q = toCam(qRow);
  const zp = p[2], zq = q[2];
  if (zp < NEAR_DEPTH_M && zq < NEAR_DEPTH_M) return null;
  if (zp < NEAR_DEPTH_M) {
    const t = (NEAR_DEPTH_M - zp) / (zq - zp);
    p = p.map((v, i) => v + (q[i] - v) * t);
  } else if (zq < NEAR_DEPTH_M) {
    const t = (NEAR_DEPTH_M - zq) / (zp - zq);
    q = q.map((v, i) => v + (p[i] - v) * t);
  }
  const px = (v) => [(cam.fx * v[0]) / v[2] + cam.cx, (cam.fy * v[1]) / v[2] + cam.cy];
  return clipSegment(px(p), px(q), cam);
}

/** @param {Segment | null} s */
const longEnough = (s) =>
  s && Math.hypot(s[1][0] - s[0][0], s[1][1] - s[0][1]) >= MIN_SEGMENT_PX ? s : null;

/** The visible piece of an infinite image line, or null. @param {number[]} line @param {Camera} cam */
export function clipLine(line, cam) {
  const [a, b, c] = line;
  const k = -c / (a * a + b * b);
  const p0 = [k * a, k * b];
  const dir = [-b, a];
  const span = 10 * (cam.width + cam.height) + Math.max(Math.abs(p0[0]), Math.abs(p0[1]));
  return longEnough(
    clipSegment([p0[0] - span * dir[0], p0[1] - span * dir[1]], [p0[0] + span * dir[0], p0[1] + span * dir[1]], cam),
  );
}

/**
 * The lines a careful person would draw on the frame a camera at `pose` sees, the camera
 * `ratio · laneWidthM` right of the left row (cropfollow.rows.annotation_from_pose).
 * Throws when a row is not in view.
 * @param {Camera} cam @param {Pose} pose @param {number} laneWidthM @param {number} ratio
 * @param {{horizonVisible?: boolean, stalkDistancesM?: number[], stalkHeightM?: number,
 *   rowFarM?: number}} [opts] rowFarM: how far ahead the row lines end (default in effect
 *   the vanishing point)
 * @returns {Lines}
 */
export function annotationFromPose(cam, pose, laneWidthM, ratio, opts = {}) {
  const {
    horizonVisible = true,
    stalkDistancesM = DEFAULT_STALK_DISTANCES_M,
    stalkHeightM = DEFAULT_STALK_HEIGHT_M,
    rowFarM = 1.0e4,
  } = opts;
  if (!(ratio > 0 && ratio < 1)) throw new Error(`the ratio must lie strictly between 0 and 1, got ${ratio}`);
  if (!(laneWidthM > 0 && pose.height_m > 0)) throw new Error("the lane width and the camera height must be positive");
  const dLeft = ratio * laneWidthM;
  const dRight = laneWidthM - dLeft;
  const visible = (p, q) => longEnough(projectSegment(cam, pose, p, q));
  const left = visible([ROW_BACK_M, dLeft, 0], [rowFarM, dLeft, 0]);
  const right = visible([ROW_BACK_M, -dRight, 0], [rowFarM, -dRight, 0]);
  if (!left || !right) {
    throw new Error(`the ${left ? "right" : "left"} row is not visible from this pose`);
  }
  const horizon = horizonVisible ? clipLine(horizonFromGravity(downInCamera(pose), cam), cam) : null;
  /** @type {Segment[]} */
  const stalks = [];
  for (const x of stalkDistancesM) {
    for (const y of [dLeft, -dRight]) {
      const s = visible([x, y, 0], [x, y, stalkHeightM]);
      if (s) stalks.push(s);
    }
  }
  return { image_size: [cam.width, cam.height], left_row: left, right_row: right, horizon, stalks };
}
