"""The simulator's commands: scenarios, schema, preview, dataset, run."""

from __future__ import annotations

import csv

import cv2

from cropfollow_tools.cli import main


def test_sim_scenarios_and_schema(capsys) -> None:
    assert main(["sim", "scenarios"]) == 0
    out = capsys.readouterr().out
    assert "late-weeds-occlusion" in out and "suite standard:" in out
    assert main(["sim", "schema"]) == 0
    assert "`crop.row_spacing_m`" in capsys.readouterr().out


def test_sim_preview_writes_a_contact_sheet(tmp_path) -> None:
    out = tmp_path / "sheet.png"
    assert (
        main(
            [
                "sim",
                "preview",
                "--scenario",
                "early-straight",
                "--scenario",
                "soybean-mid",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    sheet = cv2.imread(str(out))
    assert sheet.shape[1] == 6 * 320 and sheet.shape[0] > 2 * 240
    top, bottom = sheet[: sheet.shape[0] // 2], sheet[sheet.shape[0] // 2 :]
    assert abs(float(top.mean()) - float(bottom.mean())) > 1.0  # two different scenarios


def test_sim_dataset_command_and_bad_scenario(tmp_path, capsys) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[crop]\nkind = 'rice'\n")
    assert (
        main(
            ["sim", "dataset", "--scenario", str(bad), "--count", "2", "--out", str(tmp_path / "x")]
        )
        == 2
    )
    assert "crop.kind = 'rice' is not one of corn, soybean" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    small = tmp_path / "small.toml"
    small.write_text('base = "early-straight"\n[rows]\nrow_length_m = 10.0\n')
    out = tmp_path / "ds"
    assert (
        main(
            [
                "sim",
                "dataset",
                "--scenario",
                str(small),
                "--count",
                "5",
                "--out",
                str(out),
                "--workers",
                "1",
            ]
        )
        == 0
    )
    assert len(list(csv.DictReader((out / "labels.csv").open()))) == 5
    assert (
        main(["sim", "dataset", "--scenario", str(small), "--count", "5", "--out", str(out)]) == 2
    )
    assert "already holds a dataset" in capsys.readouterr().err


def test_sim_run_writes_metrics_plot_and_a_replayable_log(tmp_path, capsys) -> None:
    import json

    out = tmp_path / "run.json"
    log = tmp_path / "run.mcap"
    rc = main(
        [
            "sim",
            "run",
            "--scenario",
            "late-straight",
            "--system",
            "oracle",
            "--distance",
            "5",
            "--json",
            str(out),
            "--log",
            str(log),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "interventions: 0" in text and "cross-track RMSE" in text
    assert "perception results: " in text and " fused" in text
    m = json.loads(out.read_text())
    assert m["system"] == "oracle" and m["distance_m"] >= 4.9 and m["m_per_intervention"] is None
    assert out.with_suffix(".png").stat().st_size > 1000
    assert main(["agent", "replay", str(log)]) == 0
    assert "0 accept/reject decisions changed" in capsys.readouterr().out


def test_sim_run_refuses_bad_arguments_with_a_message(capsys) -> None:
    assert main(["sim", "run", "--scenario", "late-straight", "--distance", "-3"]) == 2
    assert "--distance must be positive" in capsys.readouterr().err
    assert main(["sim", "run", "--scenario", "late-straight", "--fps", "200"]) == 2
    assert "--fps must lie in" in capsys.readouterr().err


def test_sim_eval_first_seed_runs_the_later_fields(tmp_path, capsys) -> None:
    import json

    args = ["sim", "eval", "--scenario", "late-straight", "--studies", "headline"]
    args += ["--distance", "3", "--workers", "1", "--seeds", "1", "--first-seed", "3"]
    assert main([*args, "--report", str(tmp_path / "r")]) == 0
    report = (tmp_path / "r" / "report.md").read_text()
    assert "seeds [3]" in report
    assert json.loads((tmp_path / "r" / "metrics.json").read_text())["config"]["seeds"] == [3]
    capsys.readouterr()
    assert main([*args[:-2], "--first-seed", "-1", "--report", str(tmp_path / "x")]) == 2
    assert "--first-seed must be 0 or more" in capsys.readouterr().err


def test_the_perception_summary_says_what_the_estimator_made_of_the_results() -> None:
    from sim.cli import perception_summary

    updates = {"initialised": 1, "accepted": 325, "row_alone": 177, "row_not_seen": 26}
    coasts = [{"s_m": 7.6, "from_line": True}]
    assert perception_summary(updates, coasts) == (
        "perception results: 326 fused (177 from one row alone), 26 not fused: a row not seen; "
        "1 coast(s) on odometry and the gyro (1 from the lane line)"
    )
    plain = perception_summary({"accepted": 10, "gated": 2, "reset_after_rejections": 1}, [])
    assert plain == "perception results: 11 fused, 2 gated"


def test_sim_run_counts_the_lane_obstacles_and_those_no_line_passes(tmp_path, capsys) -> None:
    import json

    field = tmp_path / "lodged.toml"
    field.write_text(
        'base = "late-straight"\nseed = 7\n[rows]\nrow_length_m = 20.0\n'
        "[crop]\nlodged_per_m = 0.3\nlodged_lean_min_deg = 50.0\nlodged_lean_max_deg = 60.0\n"
    )
    out = tmp_path / "run.json"
    args = ["sim", "run", "--scenario", str(field), "--system", "oracle", "--distance", "15"]
    assert main([*args, "--json", str(out)]) == 0
    text = capsys.readouterr().out
    m = json.loads(out.read_text())
    lane = m["lane_obstacles"]
    assert lane["blocking"] >= 1 and m["blocked_interventions"] == lane["blocking"]
    line = next(x for x in text.splitlines() if x.startswith("lane obstacles: "))
    assert f"{lane['total']} covered, {lane['blocking']} blocking every line" in line
    assert f"{m['blocked_interventions']} of the interventions were at them" in line
    # a field without lane obstacles says nothing of them
    assert (
        main(["sim", "run", "--scenario", "late-straight", "--system", "oracle", "--distance", "3"])
        == 0
    )
    assert "lane obstacles" not in capsys.readouterr().out
