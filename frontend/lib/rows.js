// @ts-check
// The row lines a camera pose implies: a port of the forward model of cropfollow/rows.py
// (annotation_from_pose, with cropfollow/camera.py's Camera.resized and CameraPose), for
// drawing the model's φ, d over a clip's frame and for the lines a person starts dragging
// from. The labels themselves are always computed by the server (POST /labels/preview,
// PUT …/label); nothing here turns lines into φ or d. With a lens's distortion (Camera.distort_px,
// at the end) the lines are drawn where the recorded frame shows them. Tested against the
// Python values in tests/frontend/test_labelling.py and test_rows_distortion.py.
//
// Conventions (docs/ground-truthing.md): image x right, y down, (0, 0) the centre of the
// top-left pixel; camera X right, Y down, Z forward; row frame x forward, y left, z up.

/** @typedef {{fx: number, fy: number, cx: number, cy: number, width: number, height: number,
 *   k1?: number, k2?: number, p1?: number, p2?: number, k3?: number}} Camera k1…k3: the lens
 *   distortion (OpenCV's radial-tangential model; absent or 0: a pinhole) */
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
const ROW_FAR_M = 1.0e4; // rows end this far ahead by default: in effect the vanishing point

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
    ...cam, // the distortion coefficients act on normalised coordinates: they carry over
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

/** A row-frame segment clipped to in front of the camera, projected (pinhole pixels, not
 * clipped to the image); null when it is all behind.
 * @param {Camera} cam @param {Pose} pose @param {number[]} pRow @param {number[]} qRow
 * @returns {[number[], number[]] | null} */
function projectNear(cam, pose, pRow, qRow) {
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
  return [px(p), px(q)];
}

/** A row-frame segment projected, clipped to in front of the camera and to the image.
 * @param {Camera} cam @param {Pose} pose @param {number[]} pRow @param {number[]} qRow */
function projectSegment(cam, pose, pRow, qRow) {
  const ends = projectNear(cam, pose, pRow, qRow);
  return ends && clipSegment(ends[0], ends[1], cam);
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

/** How far left of the camera the left row is and right of it the right row (m).
 * @param {Pose} pose @param {number} laneWidthM @param {number} ratio */
function rowOffsetsM(pose, laneWidthM, ratio) {
  if (!(ratio > 0 && ratio < 1)) throw new Error(`the ratio must lie strictly between 0 and 1, got ${ratio}`);
  if (!(laneWidthM > 0 && pose.height_m > 0)) throw new Error("the lane width and the camera height must be positive");
  return [ratio * laneWidthM, laneWidthM - ratio * laneWidthM];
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
    rowFarM = ROW_FAR_M,
  } = opts;
  const [dLeft, dRight] = rowOffsetsM(pose, laneWidthM, ratio);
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

// -- lens distortion ------------------------------------------------------------------------
// The frames are what the lens recorded, but the forward model above is a pinhole's: on a
// wide lens its straight lines miss the rows the frame shows towards its edges. So the model's
// rows are drawn curved as the lens records them, and the lines a person starts from have
// their endpoints where the lens put the model's (the server undistorts what is dragged:
// cropfollow.rows.undistort_annotation). A pinhole camera draws exactly what it did before.

const DISTORTION_KEYS = ["k1", "k2", "p1", "p2", "k3"]; // cropfollow/camera.py's order
export const ROW_PATH_POINTS = 24; // points along a curved model row: smooth at tablet size
// The radius a pinhole point may have and still land in the frame is found by stepping out
// in this many steps of the frame's corner radius / RADIUS_STEPS_PER_CORNER (so up to 4×)
const RADIUS_STEPS = 400;
const RADIUS_STEPS_PER_CORNER = 100;
const RADIUS_MARGIN = 1.1; // the tangential terms move a point slightly off its radius

/** Whether the camera has lens distortion (Camera.has_distortion). @param {Camera} cam */
export function hasDistortion(cam) {
  return DISTORTION_KEYS.some((k) => (cam[k] ?? 0) !== 0);
}

/** Normalised pinhole coordinates → where the lens records them (Camera._distort_normalised).
 * @param {Camera} cam @param {number} x @param {number} y @returns {Point} */
function distortNormalised(cam, x, y) {
  const { k1 = 0, k2 = 0, p1 = 0, p2 = 0, k3 = 0 } = cam;
  const r2 = x * x + y * y;
  const radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3));
  return [x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y];
}

/** Pinhole pixels → the pixels the lens records them at (Camera.distort_px).
 * @param {Camera} cam @param {number[][]} points @returns {Point[]} */
export function distortPx(cam, points) {
  return points.map(([u, v]) => {
    const [xd, yd] = distortNormalised(cam, (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy);
    return [cam.fx * xd + cam.cx, cam.fy * yd + cam.cy];
  });
}

/** The normalised pinhole radius beyond which a point cannot be in the frame: the lens puts
 * it past the frame's farthest corner, or it lies past where the polynomial folds back
 * (r·radial stops growing; farther rays would be drawn back inside the frame).
 * @param {Camera} cam */
function pinholeRadiusLimit(cam) {
  const { k1 = 0, k2 = 0, k3 = 0 } = cam;
  const xs = [-0.5 - cam.cx, cam.width - 0.5 - cam.cx].map((v) => v / cam.fx);
  const ys = [-0.5 - cam.cy, cam.height - 0.5 - cam.cy].map((v) => v / cam.fy);
  const target = RADIUS_MARGIN * Math.max(...xs.flatMap((x) => ys.map((y) => Math.hypot(x, y))));
  const step = target / RADIUS_STEPS_PER_CORNER;
  let r = 0;
  for (let i = 0; i < RADIUS_STEPS; i++) {
    const next = r + step, r2 = next * next;
    if (1 + r2 * (3 * k1 + r2 * (5 * k2 + 7 * k3 * r2)) <= 0) break; // d(r·radial)/dr: a fold
    r = next;
    if (r * (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) >= target) break;
  }
  return r;
}

/** The longest piece of a polyline inside the image. @param {Point[]} points @param {Camera} cam */
function clipPolyline(points, cam) {
  const length = (run) => run.slice(1).reduce((s, p, i) => s + Math.hypot(p[0] - run[i][0], p[1] - run[i][1]), 0);
  /** @type {Point[]} */
  let best = [], run = [];
  for (let i = 1; i < points.length; i++) {
    const s = clipSegment(points[i - 1], points[i], cam);
    const last = run[run.length - 1];
    // a piece goes on the run when it starts where the run ends (it was not clipped there)
    if (!s || !last || s[0][0] !== last[0] || s[0][1] !== last[1]) {
      if (length(run) > length(best)) best = run;
      run = s ? [s[0]] : [];
    }
    if (s) run.push(s[1]);
  }
  if (length(run) > length(best)) best = run;
  return length(best) >= MIN_SEGMENT_PX ? best : null;
}

/** A pinhole segment (pixels) as the lens records it: ROW_PATH_POINTS points along it where
 * the frame can see it, distorted, the longest piece inside the frame; null when none.
 * @param {Camera} cam @param {number[]} a @param {number[]} b */
function distortedPath(cam, a, b) {
  const [ax, ay] = [(a[0] - cam.cx) / cam.fx, (a[1] - cam.cy) / cam.fy];
  const [dx, dy] = [(b[0] - a[0]) / cam.fx, (b[1] - a[1]) / cam.fy];
  // the part within the radius limit: |a + t·d|² ≤ R², t in [0, 1]
  const radius = pinholeRadiusLimit(cam);
  const qa = dx * dx + dy * dy, qb = 2 * (ax * dx + ay * dy), qc = ax * ax + ay * ay - radius * radius;
  const disc = qb * qb - 4 * qa * qc;
  if (qa === 0 || disc <= 0) return null;
  const t0 = Math.max(0, (-qb - Math.sqrt(disc)) / (2 * qa));
  const t1 = Math.min(1, (-qb + Math.sqrt(disc)) / (2 * qa));
  if (!(t0 < t1)) return null;
  /** @type {Point[]} */
  const points = [];
  for (let i = 0; i < ROW_PATH_POINTS; i++) {
    const t = t0 + ((t1 - t0) * i) / (ROW_PATH_POINTS - 1);
    const [xd, yd] = distortNormalised(cam, ax + t * dx, ay + t * dy);
    points.push([cam.fx * xd + cam.cx, cam.fy * yd + cam.cy]);
  }
  return clipPolyline(points, cam);
}

/**
 * The model's two rows as drawn over a recorded frame (annotationFromPose's rows, running to
 * the vanishing point): for a pinhole camera exactly its two segments; through a lens, each
 * row's pinhole line sampled, distorted and clipped to the frame. Throws when a row is not
 * in view.
 * @param {Camera} cam @param {Pose} pose @param {number} laneWidthM @param {number} ratio
 * @returns {{left_row: Point[], right_row: Point[]}}
 */
export function modelRowPaths(cam, pose, laneWidthM, ratio) {
  if (!hasDistortion(cam)) {
    const lines = annotationFromPose(cam, pose, laneWidthM, ratio, { horizonVisible: false, stalkDistancesM: [] });
    return { left_row: lines.left_row, right_row: lines.right_row };
  }
  const [dLeft, dRight] = rowOffsetsM(pose, laneWidthM, ratio);
  const path = (y) => {
    const ends = projectNear(cam, pose, [ROW_BACK_M, y, 0], [ROW_FAR_M, y, 0]);
    return ends && distortedPath(cam, ends[0], ends[1]);
  };
  const left = path(dLeft), right = path(-dRight);
  if (!left || !right) throw new Error(`the ${left ? "right" : "left"} row is not visible from this pose`);
  return { left_row: left, right_row: right };
}

/** Lines in pinhole pixels (annotationFromPose's) with every endpoint where the lens records
 * it, kept on the image: what a person would drag on the recorded frame. A pinhole camera
 * gets `lines` back as they are. @param {Camera} cam @param {Lines} lines @returns {Lines} */
export function distortLines(cam, lines) {
  if (!hasDistortion(cam)) return lines;
  const clamp = (v, hi) => Math.min(Math.max(v, -0.5), hi - 0.5);
  /** @param {Segment} s @returns {Segment} */
  const seg = (s) => {
    const [p, q] = distortPx(cam, s).map(([x, y]) => /** @type {Point} */ ([clamp(x, cam.width), clamp(y, cam.height)]));
    return [p, q];
  };
  return {
    ...lines,
    left_row: seg(lines.left_row),
    right_row: seg(lines.right_row),
    horizon: lines.horizon && seg(lines.horizon),
    stalks: lines.stalks.map(seg),
  };
}
