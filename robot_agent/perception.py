"""Perception on the robot: a verified model package run with onnxruntime on a small CPU.

``Perception.predict(frame)`` preprocesses exactly as training did (``cropfollow.preprocess``
with the input spec read from the manifest) and returns heading φ, ratio d, their σ when the
model has them, and the frame's capture time (not when inference finished). The package is
verified (signature, checksums, manifest) before anything runs, the network must take the
declared input and give the declared outputs, and a smoke test on a blank frame must give
finite numbers; otherwise the package is refused with a message that says why.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cropfollow.keypoints import KEYPOINT_OUTPUTS, KEYPOINT_SIGMA_OUTPUTS, CameraGeometry
from cropfollow.modelpack import (
    Package,
    PackageError,
    check_network,
    load_public_key,
    open_package,
)
from cropfollow.preprocess import InputSpec, prepare
from robot_agent.hardware import CameraFrame
from robot_agent.records import PerceptionResult
from robot_agent.row_visibility import (
    DEFAULT_VISIBILITY,
    VisibilityConfig,
    row_view,
    unseen_rows,
)

DEFAULT_THREADS = 2  # the robot's NUC-class CPU; the paper's ran the model at about 20 FPS


def make_session(network: bytes, threads: int = DEFAULT_THREADS) -> Any:
    """An onnxruntime session for a small CPU: fixed thread counts, no spinning."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Spinning threads burn the cores that the estimator and controller need between frames.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    return ort.InferenceSession(network, so, providers=["CPUExecutionProvider"])


def load_networks(package: Package, threads: int, one_row: bool = True) -> tuple[Any, Any]:
    """Sessions for the package's network and its one-row network (None without one, or
    with ``one_row`` false), each checked to take the manifest's input and give its outputs;
    PackageError saying which does not load."""
    m = package.manifest
    sessions = []
    for label, name, network in (
        ("network", m.network, package.network_bytes()),
        (
            "one-row network",
            m.one_row_network,
            package.one_row_network_bytes() if one_row else None,
        ),
    ):
        if network is None:
            sessions.append(None)
            continue
        try:
            session = make_session(network, threads)
        except Exception as exc:  # onnxruntime raises its own types for a bad graph
            raise PackageError(f"the {label} {name} does not load: {exc}") from exc
        check_network(package, session)
        sessions.append(session)
    return sessions[0], sessions[1]


class Perception:
    """One verb: ``predict(frame) → PerceptionResult``.

    A keypoint-family package (manifest ``family: keypoints``) needs the robot's
    ``geometry`` (camera calibration and mount roll and pitch): its network gives the rows'
    keypoints, and φ, d and their σ come from them by geometry (``cropfollow.keypoints``).

    With a ``geometry`` (either family), each result also says how visible each row is where
    it puts them (``row_visibility``: ``robot_agent.row_visibility`` with ``visibility``, the
    lane width and camera height; None disables it), so that the agent knows a row it cannot
    see from one the network merely guesses.

    A package with a one-row network (``Manifest.one_row_network``) has it answer instead
    on the frames where the main network's result sees exactly one row with the canopy open;
    its results are trusted from one row (``one_row``). ``use_one_row_network=False`` runs the
    main network alone on every frame (to measure it).
    """

    def __init__(
        self,
        package: Package,
        threads: int = DEFAULT_THREADS,
        geometry: CameraGeometry | None = None,
        visibility: VisibilityConfig | None = DEFAULT_VISIBILITY,
        use_one_row_network: bool = True,
    ) -> None:
        self.package = package
        self.visibility = visibility
        self.family = package.manifest.family
        if self.family == "keypoints" and geometry is None:
            raise PackageError(
                f"{package.manifest.version} is a keypoint model: φ and d come from its "
                "keypoints with the robot's camera calibration and mount; give the robot "
                "them ([camera] calibration, mount_roll_deg and mount_pitch_deg in robot.toml)"
            )
        self.geometry = geometry
        # the one-row network runs only where the main one's result sees one row with the
        # canopy open (Manifest.one_row_network; docs/perception.md, "Following one row")
        self.session, self.one_row_session = load_networks(package, threads, use_one_row_network)
        self.spec = InputSpec.from_dict(package.manifest.input)  # as check_network read it
        # each session's output names, read once: predict runs per frame
        self._outputs = {
            id(s): [o.name for o in s.get_outputs()]
            for s in (self.session, self.one_row_session)
            if s is not None
        }
        self.version = package.manifest.version
        # the package says its network was trained and measured on frames with a row missing
        # (`cropfollow model pack --one-row`; docs/perception.md, "Following one row")
        self.one_row = package.manifest.training.get("one_row") is True
        blank = prepare(np.zeros((self.spec.height, self.spec.width, 3), np.uint8), self.spec)
        for session in (self.session, self.one_row_session):
            if session is None:
                continue
            heading, ratio, _ = self._run(session, blank, (0.0, 0.0))
            if not (math.isfinite(heading) and math.isfinite(ratio)):
                raise PackageError(
                    "smoke test failed: the network gives non-finite outputs on a blank frame"
                )

    @classmethod
    def from_file(
        cls,
        path: Path,
        trusted_keys: list[Path],
        threads: int = DEFAULT_THREADS,
        geometry: CameraGeometry | None = None,
        visibility: VisibilityConfig | None = DEFAULT_VISIBILITY,
        use_one_row_network: bool = True,
    ) -> Perception:
        keys = [load_public_key(k) for k in trusted_keys]
        return cls(open_package(path, keys), threads, geometry, visibility, use_one_row_network)

    def predict_image(
        self,
        image_bgr: NDArray[np.uint8],
        stamp_s: float,
        tilt_deg: tuple[float, float] = (0.0, 0.0),
    ) -> PerceptionResult:
        """``tilt_deg``: the robot's (roll, pitch) on top of the camera mount, for keypoint
        models (an IMU's; zero without one)."""
        x = prepare(image_bgr, self.spec)
        result = self._result(self.session, x, image_bgr, stamp_s, tilt_deg, self.one_row)
        if self.one_row_session is not None and _sees_one_row(result):
            # the main network's φ over a missing row turns towards it (docs/perception.md,
            # "Following one row"); the one-row network, trained on such frames, answers instead
            return self._result(self.one_row_session, x, image_bgr, stamp_s, tilt_deg, True)
        return result

    def _result(
        self,
        session: Any,
        x: NDArray[np.float32],
        image_bgr: NDArray[np.uint8],
        stamp_s: float,
        tilt_deg: tuple[float, float],
        one_row: bool,
    ) -> PerceptionResult:
        heading, ratio, sigmas = self._run(session, x, tilt_deg)
        visibility, closed = self._visibility(image_bgr, heading, ratio, sigmas[1], tilt_deg)
        return PerceptionResult(
            heading_deg=heading,
            distance_ratio=ratio,
            sigma_heading_deg=sigmas[0],
            sigma_ratio=sigmas[1],
            stamp_s=stamp_s,
            model_version=self.version,
            row_visibility=visibility,
            canopy_closed=closed,
            one_row=one_row,
        )

    def _run(
        self, session: Any, x: NDArray[np.float32], tilt_deg: tuple[float, float]
    ) -> tuple[float, float, tuple[float | None, float | None]]:
        """φ, d and their σ from one network on the prepared input."""
        names = self._outputs[id(session)]
        out = dict(
            zip(names, session.run(names, {self.package.manifest.input_name: x}), strict=True)
        )
        if self.family == "keypoints":
            assert self.geometry is not None
            r = self.geometry.decode(
                [float(out[n][0]) for n in KEYPOINT_OUTPUTS],
                [float(out[n][0]) for n in KEYPOINT_SIGMA_OUTPUTS],
                self.spec.width,
                self.spec.height,
                tilt_deg,
            )
            return r.heading_deg, r.distance_ratio, (r.heading_sigma_deg, r.distance_ratio_sigma)
        # the network's output names are the exporter's (training/export.py); the records'
        # σ names are the wire's (robot_agent.records)
        hs = out.get("heading_sigma_deg")
        ds = out.get("distance_ratio_sigma")
        return (
            float(out["heading_deg"][0]),
            float(out["distance_ratio"][0]),
            (None if hs is None else float(hs[0]), None if ds is None else float(ds[0])),
        )

    def _visibility(
        self,
        image_bgr: NDArray[np.uint8],
        heading_deg: float,
        ratio: float,
        sigma_ratio: float | None,
        tilt_deg: tuple[float, float],
    ) -> tuple[tuple[float, float] | None, bool | None]:
        """Row visibility where this result puts the rows, and whether the canopy was closed
        over the frame; (None, None) without a geometry, with the check disabled, or for a
        result that is not finite (safety refuses it anyway)."""
        if self.geometry is None or self.visibility is None:
            return None, None
        if not (math.isfinite(heading_deg) and math.isfinite(ratio)) or image_bgr.ndim != 3:
            return None, None
        return row_view(
            image_bgr, heading_deg, ratio, self.geometry, self.visibility, tilt_deg, sigma_ratio
        )

    def predict(self, frame: CameraFrame) -> PerceptionResult:
        """A camera frame → its result, stamped with its capture time (a keypoint model
        decodes with the frame's IMU tilt on top of the mount)."""
        return self.predict_image(frame.image, frame.stamp_s, frame.tilt_deg or (0.0, 0.0))


def _sees_one_row(result: PerceptionResult) -> bool:
    """Whether a result sees exactly one of the two rows with the canopy open: where the
    one-row network answers instead (a closed canopy's visibility comes from σ and says
    nothing of which row is missing)."""
    return (
        result.canopy_closed is False
        and result.row_visibility is not None
        and len(unseen_rows(result.row_visibility)) == 1
    )
