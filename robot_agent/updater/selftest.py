"""The self-test: the package's own test vectors (``Manifest.test_vectors``, written by
``cropfollow model pack``) run through the verified network exactly as the robot feeds it
(``cropfollow.preprocess.normalise``), every output within the declared tolerance.

It catches a network that gives constants, NaN or a mirrored heading where the packer's
network did not: the vectors are the frames with the extreme heading and ratio. A package
without vectors fails it (docs/ota.md, "Self-test", says why it is not waved through)."""

from __future__ import annotations

import math
from typing import Any

from cropfollow.modelpack import Package, PackageError, SelfTestVectors, decode_test_frame
from cropfollow.preprocess import InputSpec, normalise


class SelfTestError(PackageError):
    """The network does not reproduce its own test vectors; the message says where."""


NO_VECTORS = "no test vectors: re-pack with `cropfollow model pack`"


def run_self_test(package: Package, session: Any, one_row_session: Any = None) -> str:
    """A one-line summary if every vector reproduces; SelfTestError saying which did not.
    A package with a one-row network (``Manifest.one_row_network``) must also reproduce its
    one-row vectors on ``one_row_session``."""
    m = package.manifest
    if m.test_vectors is None:
        raise SelfTestError(NO_VECTORS)
    summary = _reproduce(m.test_vectors, package, session, "test vector")
    if m.one_row_network is None:
        return summary
    if m.one_row_test_vectors is None:
        raise SelfTestError(
            f"the one-row network {m.one_row_network} has no test vectors: re-pack with "
            "`cropfollow model add-one-row`"
        )
    if one_row_session is None:
        raise SelfTestError(f"the one-row network {m.one_row_network} was not loaded to test")
    one_row = _reproduce(m.one_row_test_vectors, package, one_row_session, "one-row test vector")
    return f"{summary}; {one_row}"


def _reproduce(vectors: SelfTestVectors, package: Package, session: Any, what: str) -> str:
    m = package.manifest
    spec = InputSpec.from_dict(m.input)
    tol = vectors.tolerance
    names = [o.name for o in session.get_outputs()]
    worst: tuple[float, str] = (0.0, "")
    for i, vector in enumerate(vectors.vectors):
        missing = sorted(set(vector.outputs) - set(tol))
        if missing:
            raise SelfTestError(f"{what} {i} has no tolerance for {', '.join(missing)}")
        x = normalise(decode_test_frame(vector, spec), spec)[None]
        got = dict(zip(names, session.run(names, {m.input_name: x}), strict=True))
        for name, want in vector.outputs.items():
            if name not in got:
                raise SelfTestError(f"the network has no output {name} that {what} {i} checks")
            value = float(got[name].reshape(-1)[0])
            if not math.isfinite(value):
                raise SelfTestError(f"{what} {i}: {name} is {value} (expected {want:.4g})")
            off = abs(value - want)
            if off > tol[name]:
                raise SelfTestError(
                    f"{what} {i}: {name} is {value:.4g}, expected {want:.4g} "
                    f"± {tol[name]:g} (off by {off:.3g})"
                )
            if off / tol[name] >= worst[0]:
                worst = (off / tol[name], f"{name} off by {off:.2g} (tolerance {tol[name]:g})")
    return f"{len(vectors.vectors)} {what}s reproduce; worst {worst[1]}"
