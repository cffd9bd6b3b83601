"""A package's one-row network: packed, verified, self-tested, and run by the robot's
perception only on the frames where the main network's result sees one row with the canopy
open (docs/perception.md, "Following one row")."""

from __future__ import annotations

from pathlib import Path

import pytest

from cropfollow.modelpack import PackageError, open_package
from robot_agent.hardware import CameraFrame
from robot_agent.perception import Perception, make_session
from robot_agent.updater.selftest import SelfTestError, run_self_test
from tests.fleet import TINY_IO, package_bytes
from tests.robot_agent.test_row_visibility import GEOMETRY, _frame
from tests.robot_agent.updater.ota_fixtures import candidate_frames, keypair
from training.packaging import make_test_vectors

# the frames' rows: where both networks put them closely enough for the bands to find them
D, HEADING_DEG = 0.45, 3.0
MAIN = (HEADING_DEG, D, 2.0, 0.04)  # φ [°], d, σ_φ [°], σ_d
ONE_ROW = (HEADING_DEG + 0.5, D + 0.01, 3.0, 0.05)
OUTPUTS = ("heading_deg", "distance_ratio", "heading_sigma_deg", "distance_ratio_sigma")
IO = {
    **TINY_IO,
    "outputs": [
        {"name": "heading_deg", "unit": "deg"},
        {"name": "distance_ratio", "unit": "1"},
        {"name": "heading_sigma_deg", "unit": "deg"},
        {"name": "distance_ratio_sigma", "unit": "1"},
    ],
}


def constant_network(values: tuple[float, float, float, float]) -> bytes:
    """A network with the tiny package's input that answers ``values`` (φ, d and their σ)
    whatever the frame (plus 0 × the frame's mean, so that it reads its input)."""
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, 24, 32])
    outs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["N"]) for n in OUTPUTS]
    init = [
        helper.make_tensor("axes", TensorProto.INT64, [3], [1, 2, 3]),
        helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0]),
        *(
            helper.make_tensor(f"c_{n}", TensorProto.FLOAT, [], [v])
            for n, v in zip(OUTPUTS, values, strict=True)
        ),
    ]
    nodes = [
        helper.make_node("ReduceMean", ["image", "axes"], ["mean"], keepdims=0),
        helper.make_node("Mul", ["mean", "zero"], ["zeroed"]),
        *(helper.make_node("Add", ["zeroed", f"c_{n}"], [n]) for n in OUTPUTS),
    ]
    graph = helper.make_graph(nodes, "constant", [x], outs, initializer=init)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model.SerializeToString()


def _vectors(network: bytes) -> dict[str, object]:
    return make_test_vectors(make_session(network, 1), IO, candidate_frames()).model_dump()


def two_network_package(
    key: Path,
    version: str = "t-1",
    main: bytes | None = None,
    one_row: bytes | None = None,
    vectors: bool = True,
    **manifest: object,
) -> bytes:
    """A signed package of two networks (default: constant ones answering MAIN and ONE_ROW),
    with test vectors for both unless ``vectors`` is false (networks that do not run)."""
    from cropfollow.modelpack import load_private_key, pack

    main = constant_network(MAIN) if main is None else main
    one_row = constant_network(ONE_ROW) if one_row is None else one_row
    fields = {
        "name": "cropfollow-perception",
        "version": version,
        "created_utc": "2026-12-21T00:00:00Z",
        "architecture": "test",
        "variant": "combined",
        "precision": "fp32",
        "network": "model.onnx",
        "one_row_network": "one_row.onnx",
        **IO,
        "training": {"data": "test"},
        "metrics": {},
        "test_vectors": _vectors(main) if vectors else None,
        "one_row_test_vectors": _vectors(one_row) if vectors else None,
    }
    fields.update(manifest)
    return pack(fields, {"model.onnx": main, "one_row.onnx": one_row}, load_private_key(key))


def _result(perception: Perception, rows: tuple[bool, bool], canopy: bool = False):  # type: ignore[no-untyped-def]
    frame = _frame(D, HEADING_DEG, rows, canopy=canopy)
    return perception.predict(CameraFrame(frame, 1.0, 1))


def test_the_one_row_network_answers_only_where_the_main_one_sees_one_row(tmp_path) -> None:
    keys = keypair(tmp_path)
    package = open_package(two_network_package(keys.private), keys.trusted())
    perception = Perception(package, threads=1, geometry=GEOMETRY)
    assert perception.one_row_session is not None
    both = _result(perception, (True, True))
    assert (both.heading_deg, both.distance_ratio) == pytest.approx(MAIN[:2])
    assert both.one_row is False  # the main network is not trusted from one row
    for rows, missing in (((False, True), "left"), ((True, False), "right")):
        alone = _result(perception, rows)
        # the one-row network's answer, its own visibility, trusted from one row
        assert (alone.heading_deg, alone.distance_ratio) == pytest.approx(ONE_ROW[:2]), missing
        assert (alone.sigma_heading_deg, alone.sigma_ratio) == pytest.approx(ONE_ROW[2:])
        assert alone.one_row is True
        assert alone.row_visibility is not None
        names = ("left", "right")
        assert [n for n, v in zip(names, alone.row_visibility, strict=True) if v < 0.5] == [missing]
    # no row at all, or a closed canopy (visibility from σ: which row is missing is not
    # known): the main network's result, and the agent coasts on it as before
    bare = _result(perception, (False, False))
    assert bare.distance_ratio == pytest.approx(MAIN[1]) and bare.one_row is False
    closed = _result(perception, (False, True), canopy=True)
    assert closed.canopy_closed is True
    assert closed.distance_ratio == pytest.approx(MAIN[1]) and closed.one_row is False


def test_without_a_geometry_or_when_told_not_to_the_one_row_network_never_runs(tmp_path) -> None:
    """No camera geometry: no row visibility, so no frame is known to show one row; and
    ``use_one_row_network=False`` measures the main network alone."""
    keys = keypair(tmp_path)
    package = open_package(two_network_package(keys.private), keys.trusted())
    r = _result(Perception(package, threads=1), (False, True))
    assert r.distance_ratio == pytest.approx(MAIN[1]) and r.row_visibility is None
    alone = Perception(package, threads=1, geometry=GEOMETRY, use_one_row_network=False)
    assert alone.one_row_session is None
    r = _result(alone, (False, True))
    assert r.distance_ratio == pytest.approx(MAIN[1]) and r.one_row is False
    assert r.row_visibility is not None and r.row_visibility[0] < 0.5  # it does see one row


def test_a_package_without_its_one_row_network_or_with_it_twice_is_refused(tmp_path) -> None:
    from cropfollow.modelpack import load_private_key, pack

    keys = keypair(tmp_path)
    main = constant_network(MAIN)
    fields = {
        "name": "cropfollow-perception",
        "version": "t-2",
        "created_utc": "2026-12-21T00:00:00Z",
        "architecture": "test",
        "variant": "combined",
        "precision": "fp32",
        "network": "model.onnx",
        **IO,
        "training": {},
        "metrics": {},
    }
    with pytest.raises(PackageError, match=r"'one_row\.onnx' is not among the packed files"):
        pack(
            {**fields, "one_row_network": "one_row.onnx"},
            {"model.onnx": main},
            load_private_key(keys.private),
        )
    with pytest.raises(PackageError, match="a file of its own"):
        pack(
            {**fields, "one_row_network": "model.onnx"},
            {"model.onnx": main},
            load_private_key(keys.private),
        )
    # a package without one keeps the manifest it had: no one-row fields written
    plain = open_package(package_bytes(keys.private, "t-3"), keys.trusted())
    assert plain.manifest.one_row_network is None and plain.one_row_network_bytes() is None
    assert plain.manifest.networks() == ("model.onnx",)


def test_the_self_test_runs_the_one_row_networks_vectors_too(tmp_path) -> None:
    keys = keypair(tmp_path)
    good = open_package(two_network_package(keys.private), keys.trusted())
    main = make_session(good.network_bytes(), 1)
    one_row_bytes = good.one_row_network_bytes()
    assert one_row_bytes is not None
    one_row = make_session(one_row_bytes, 1)
    summary = run_self_test(good, main, one_row)
    assert "test vectors reproduce" in summary and "one-row test vectors reproduce" in summary
    with pytest.raises(SelfTestError, match="was not loaded"):
        run_self_test(good, main)
    # the main network's vectors beside the one-row network: its answers differ by 0.5° and 0.01
    swapped = open_package(
        two_network_package(
            keys.private, "t-4", one_row_test_vectors=_vectors(constant_network(MAIN))
        ),
        keys.trusted(),
    )
    with pytest.raises(
        SelfTestError, match=r"one-row test vector 0: (heading_deg|distance_ratio) is"
    ):
        run_self_test(swapped, main, one_row)
    bare = two_network_package(keys.private, "t-5", one_row_test_vectors=None)
    with pytest.raises(SelfTestError, match="has no test vectors"):
        run_self_test(open_package(bare, keys.trusted()), main, one_row)


def test_the_shipped_package_loads_both_networks_and_passes_its_self_test() -> None:
    from sim.closed_loop import DEFAULT_KEY, DEFAULT_MODEL

    perception = Perception.from_file(DEFAULT_MODEL, [DEFAULT_KEY], threads=1, geometry=GEOMETRY)
    assert perception.one_row_session is not None and perception.one_row is False
    summary = run_self_test(perception.package, perception.session, perception.one_row_session)
    assert "one-row test vectors reproduce" in summary
