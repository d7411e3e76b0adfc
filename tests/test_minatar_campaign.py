"""The MinAtar campaign's bookkeeping (``benchmarks/minatar.py``): a finished cell's compact JSON,
the order of the cells and the report read from the JSON files alone."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("minatar")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def campaign(monkeypatch, tmp_path):
    spec = importlib.util.spec_from_file_location("minatar_campaign", ROOT / "benchmarks" / "minatar.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    monkeypatch.setattr(module, "RESULTS", tmp_path / "results")
    return module


def finished_cell(
    campaign, final: list[float], curve: list[list[float]] | None = None, game="Breakout-v1", name="minatar"
) -> dict:
    """A current ``name`` cell's JSON on ``game`` of 4 seeds x 1M steps with ``final`` returns
    (its curve: ``curve``, per seed, ending at 1M steps; by default ``final`` alone)."""
    curve = curve or [[value] for value in final]
    steps = list(range(1_000_000 - 500_000 * (len(curve[0]) - 1), 1_000_001, 500_000))
    return {
        "game": game,
        "preset": campaign.RUNS[name][0],
        "settings": campaign.current_settings(game, name),
        "num_seeds": 4,
        "total_steps": 1_000_000,
        "final_eval_return": final,
        "eval_curve": {"step": steps, "eval_return": curve},
        "wall_s": 3000.0,
        "sps": 1333.3,
        "commit": "0" * 40,
    }


def test_a_finished_cell_writes_its_compact_result(campaign, tmp_path):
    out = tmp_path / "runs" / "minatar" / "Breakout-v1"
    command = [sys.executable, "-m", "jaxdqn.cli", "train", "--preset", "minatar", "--env-id", "MinAtar/Breakout-v1"]
    command += ["--num-seeds", "2", "--total-steps", "1200", "--out", str(out), "--loop.eval-every", "400"]
    command += ["--loop.eval-episodes", "1", "--checkpoint-every", "0"]
    subprocess.run(command, check=True, capture_output=True, cwd=tmp_path)
    campaign.RESULTS.mkdir(parents=True)
    result = campaign.cell_result("Breakout-v1", "minatar", out, campaign.commit())
    assert (result["game"], result["preset"], result["num_seeds"], result["total_steps"]) == (
        "Breakout-v1",
        "minatar",
        2,
        1200,
    )
    assert result["eval_curve"]["step"] == [400, 800, 1200]
    curve = np.asarray(result["eval_curve"]["eval_return"])
    assert curve.shape == (2, 3)
    np.testing.assert_allclose(curve[:, -1], result["final_eval_return"], atol=1e-4)
    train = result["train_curve"]
    assert train["step"][-1] == 1200 and np.asarray(train["episodic_return"]).shape == (2, len(train["step"]))
    assert result["minatar"] and result["machine"]["llvm_cpu"] and len(result["commit"]) >= 40
    settings = result["settings"]  # the run's own: 2 seeds, 1200 steps, not the cell's
    assert (settings["num_seeds"], settings["network"]["torso"]) == (2, "minatar") and "out" not in settings
    assert len(json.dumps(result)) < 4000  # compact: committed as it is


def test_the_cells_pair_each_games_presets_and_the_report_reads_the_json_files(campaign, capsys):
    assert len(campaign.CELLS) == 10 and campaign.CELLS[:2] == (
        ("Breakout-v1", "minatar"),
        ("Breakout-v1", "rainbow-minatar"),
    )
    campaign.RESULTS.mkdir(parents=True)
    cell = finished_cell(campaign, [9.0, 10.0, 11.0, 12.0], curve=[[8, 9], [9, 10], [10, 11], [11, 12]])
    campaign.cell_file("Breakout-v1", "minatar").write_text(json.dumps(cell))
    campaign.report(plots=False)
    out = capsys.readouterr().out
    assert "| Breakout-v1 | `minatar` | 4 x 1,000,000 | 10.50 (" in out and "| 9.5 / 10 |" in out
    assert "| 10.00 | 9.5 / 10 |" in out  # the last evaluations' mean, (8 + 9 + ... + 12) / 8
    assert "cells done: 1 of 10, 0 of them stale; missing: Breakout-v1 rainbow-minatar," in out
    assert "at or above `minatar` (final mean): 0 of 0 games" in out


def test_the_report_counts_the_games_where_rainbow_is_at_or_above_dqn(campaign, capsys):
    campaign.RESULTS.mkdir(parents=True)
    for game, dqn, rainbow in (("Breakout-v1", 10.0, 8.0), ("Asterix-v1", 5.0, 5.0), ("Freeway-v1", 50.0, 51.0)):
        for preset, final in (("minatar", dqn), ("rainbow-minatar", rainbow)):
            cell = finished_cell(campaign, [final] * 4, game=game, name=preset)
            campaign.cell_file(game, preset).write_text(json.dumps(cell))
    seaquest = finished_cell(campaign, [1.0] * 4, game="Seaquest-v1")  # no pair yet
    campaign.cell_file("Seaquest-v1", "minatar").write_text(json.dumps(seaquest))
    campaign.report(plots=False)
    assert "`rainbow-minatar` at or above `minatar` (final mean): 2 of 3 games" in capsys.readouterr().out


def test_the_report_compares_at_one_replay_ratio_too_on_final_and_late_means(campaign, capsys):
    campaign.RESULTS.mkdir(parents=True)
    runs = {  # name -> (final, the last 8 evaluations' level)
        "minatar": (12.0, 9.0),
        "rainbow-minatar": (7.0, 6.0),
        "rainbow-minatar-train-freq-1": (11.0, 10.0),
        "minatar-train-freq-4": (8.0, 5.0),
    }
    for name, (final, late) in runs.items():
        cell = finished_cell(campaign, [final] * 4, curve=[[late] * 7 + [final]] * 4, name=name)
        campaign.cell_file("Breakout-v1", name).write_text(json.dumps(cell))
    campaign.report(plots=False)
    out = capsys.readouterr().out
    counts = "(final mean): {} of 1 games with both cells current; last 8 evals: {} of 1"
    assert "`rainbow-minatar` at or above `minatar` " + counts.format(0, 0) in out
    assert "`rainbow-minatar-train-freq-1` at or above `minatar` " + counts.format(0, 1) in out
    assert "`rainbow-minatar` at or above `minatar-train-freq-4` " + counts.format(0, 1) in out


def test_a_cell_whose_preset_changed_since_is_stale_reported_and_rerun_next(campaign, capsys):
    campaign.RESULTS.mkdir(parents=True)
    for game, preset in campaign.CELLS:
        campaign.cell_file(game, preset).write_text(
            json.dumps(finished_cell(campaign, [5.0] * 4, game=game, name=preset))
        )
    assert all(not campaign.stale_because(*cell) for cell in campaign.CELLS)
    old = finished_cell(campaign, [8.0] * 4, game="Breakout-v1", name="rainbow-minatar")
    old["settings"]["network"]["v_max"] = 100.0  # trained before the preset's support changed
    campaign.cell_file("Breakout-v1", "rainbow-minatar").write_text(json.dumps(old))
    assert campaign.stale_because("Breakout-v1", "rainbow-minatar") == ["network.v_max"]
    campaign.report(plots=False)
    out = capsys.readouterr().out
    assert "| Breakout-v1 | `rainbow-minatar` (stale) |" in out
    assert "stale (to rerun: its settings changed since): Breakout-v1 rainbow-minatar: network.v_max" in out
    assert "(final mean): 4 of 4 games with both cells current" in out  # Breakout's pair left out
    assert "cells done: 10 of 10, 1 of them stale; missing: none" in out
    ran = []
    campaign.run_cell = lambda *cell_and_flags: ran.append(cell_and_flags[:2])
    campaign.report = lambda: None
    campaign.sys.argv = ["minatar.py", "--next"]
    campaign.main()
    assert ran == [("Breakout-v1", "rainbow-minatar")]


def test_settings_compare_over_the_fields_both_have(campaign):
    recorded = {"network": {"v_max": 100.0}, "seed": 1}
    assert campaign.changed_settings(recorded, {"network": {"v_max": 100.0, "added_later": 3}, "seed": 1}) == []
    assert campaign.changed_settings(recorded, {"network": {"v_max": 10.0}, "seed": 2}) == ["network.v_max", "seed"]


def test_a_run_folder_trained_with_other_settings_is_refused(campaign, monkeypatch, tmp_path):
    import dataclasses

    from jaxdqn.cli import parse_train_config

    out = tmp_path / "out"
    out.mkdir()
    config = dataclasses.asdict(parse_train_config(campaign.train_flags("Asterix-v1", "rainbow-minatar")))
    config["network"]["v_max"] = 100.0
    (out / "config.json").write_text(json.dumps(config))
    commands = []
    monkeypatch.setattr(campaign.subprocess, "run", lambda command, **kwargs: commands.append(command))
    with pytest.raises(
        SystemExit, match=r"out: trained with other settings than rainbow-minatar on Asterix-v1 .*network.v_max"
    ):
        campaign.train_cell("Asterix-v1", "rainbow-minatar", out, nice=0)
    assert commands == []
    config["network"]["v_max"] = 10.0  # the preset's: the run folder goes on
    (out / "config.json").write_text(json.dumps(config))
    campaign.train_cell("Asterix-v1", "rainbow-minatar", out, nice=0)
    assert len(commands) == 1


def test_a_control_trains_its_preset_with_its_flags_and_reports_beside_the_cells(
    campaign, monkeypatch, tmp_path, capsys
):
    commands = []
    monkeypatch.setattr(campaign.subprocess, "run", lambda command, **kwargs: commands.append(command))
    campaign.train_cell("Breakout-v1", "minatar-train-freq-4", tmp_path / "out", nice=0)
    (command,) = commands
    assert command[command.index("--preset") + 1] == "minatar"
    assert command[command.index("--loop.train-freq") + 1] == "4"
    assert ("Breakout-v1", "minatar-train-freq-4") not in campaign.CELLS  # a control, not a cell
    campaign.RESULTS.mkdir(parents=True)
    cell = {
        **finished_cell(campaign, [5.0, 6.0, 7.0, 8.0], name="minatar-train-freq-4"),
        "control": "minatar-train-freq-4",
    }
    campaign.cell_file("Breakout-v1", "minatar-train-freq-4").write_text(json.dumps(cell))
    campaign.report(plots=False)
    out = capsys.readouterr().out
    assert "| Breakout-v1 | `minatar-train-freq-4` | 4 x 1,000,000 | 6.50 (" in out
    assert "cells done: 0 of 10" in out


def test_every_cell_and_control_resolves_and_a_control_differs_from_its_preset_only_by_its_flags(campaign):
    """A control whose flags ``jaxdqn train`` rejects would fail only once a session starts it;
    each resolves here, to its preset's settings changed where its flags say."""
    for game in campaign.GAMES:
        for name, (preset, _) in campaign.RUNS.items():
            settings = campaign.current_settings(game, name)
            assert settings["env_id"] == f"MinAtar/{game}" and settings["total_steps"] == campaign.TOTAL_STEPS
            changed = campaign.changed_settings(campaign.current_settings(game, preset), settings)
            assert changed == ([] if name == preset else ["loop.train_freq"]), (game, name, changed)
    assert campaign.current_settings("Breakout-v1", "rainbow-minatar-train-freq-1")["loop"]["train_freq"] == 1
    assert campaign.current_settings("Breakout-v1", "minatar-train-freq-4")["loop"]["train_freq"] == 4
    assert {name for pair in campaign.COMPARISONS for name in pair} <= campaign.RUNS.keys()  # no silent 0 of 0


def finished_part(campaign, seeds: range, final: list[float], game="Freeway-v1", name="rainbow-minatar") -> dict:
    """The JSON of ``name``'s part of ``seeds`` on ``game`` (``cell_result``'s fields), whose
    seed ``s`` evaluates ``final[i]`` at 1M steps and ``s`` at 500k."""
    steps = [500_000, 1_000_000]
    return {
        **finished_cell(campaign, final, [[float(s), value] for s, value in zip(seeds, final)], game, name),
        "settings": campaign.current_settings(game, name, seeds),
        "num_seeds": len(seeds),
        "train_curve": {"step": steps, "episodic_return": [[float(s), 2.0 * s] for s in seeds]},
        "wall_s": 1000.0 * len(seeds),
        "jaxdqn": "0.3.0",
        "minatar": "1.0.15",
        "machine": {"cpu": "x"},
        "finished": f"2026-12-2{seeds[0]}",
    }


def test_a_part_of_a_cell_trains_its_seeds_alone_with_the_keys_they_have_in_the_cell(campaign):
    flags = campaign.train_flags("Freeway-v1", "rainbow-minatar-train-freq-1", range(2, 3))
    assert flags[flags.index("--num-seeds") + 1] == "1" and flags[flags.index("--first-seed") + 1] == "2"
    assert "--first-seed" not in campaign.train_flags("Freeway-v1", "rainbow-minatar-train-freq-1", range(0, 2))
    whole = campaign.current_settings("Freeway-v1", "minatar")
    assert (whole["num_seeds"], whole["first_seed"]) == (4, 0)
    part = campaign.current_settings("Freeway-v1", "minatar", range(2, 4))
    assert (part["num_seeds"], part["first_seed"]) == (2, 2)
    assert campaign.changed_settings(whole, part) == ["first_seed", "num_seeds"]


def test_parts_holding_every_seed_once_merge_into_the_cell(campaign, capsys):
    parts = campaign.RESULTS / "parts"
    parts.mkdir(parents=True)
    for seeds, final in ((range(2, 3), [30.0]), (range(0, 2), [10.0, 20.0])):
        campaign.part_file("Freeway-v1", "rainbow-minatar", seeds).write_text(
            json.dumps(finished_part(campaign, seeds, final))
        )
    assert campaign.merge_parts("Freeway-v1", "rainbow-minatar") is None  # seed 3 is missing
    campaign.report(plots=False)
    assert "in parts: Freeway-v1 rainbow-minatar: seeds 0, 1, 2 of 0 .. 3 done" in capsys.readouterr().out
    last = finished_part(campaign, range(3, 4), [40.0])
    campaign.part_file("Freeway-v1", "rainbow-minatar", range(3, 4)).write_text(json.dumps(last))
    cell = campaign.merge_parts("Freeway-v1", "rainbow-minatar")
    assert cell["final_eval_return"] == [10.0, 20.0, 30.0, 40.0] and cell["num_seeds"] == 4
    assert cell["eval_curve"] == {"step": [500_000, 1_000_000], "eval_return": [[0, 10], [1, 20], [2, 30], [3, 40]]}
    assert cell["train_curve"]["episodic_return"] == [[0, 0], [1, 2], [2, 4], [3, 6]]
    assert cell["wall_s"] == 4000.0 and cell["sps"] == 1000.0
    assert [part["seeds"] for part in cell["parts"]] == [[0, 1], [2], [3]]
    assert cell["finished"] == "2026-12-23"
    campaign.cell_file("Freeway-v1", "rainbow-minatar").write_text(json.dumps(cell))
    assert campaign.stale_because("Freeway-v1", "rainbow-minatar") == []  # the whole cell's settings
    campaign.report(plots=False)
    assert "| Freeway-v1 | `rainbow-minatar` | 4 x 1,000,000 | 25.00 (" in capsys.readouterr().out


def test_parts_trained_with_different_settings_are_not_merged(campaign):
    (campaign.RESULTS / "parts").mkdir(parents=True)
    for seeds in (range(0, 2), range(2, 4)):
        part = finished_part(campaign, seeds, [1.0, 2.0])
        if seeds[0]:
            part["settings"]["optim"]["learning_rate"] *= 2
        campaign.part_file("Freeway-v1", "rainbow-minatar", seeds).write_text(json.dumps(part))
    refused = r"parts of rainbow-minatar on Freeway-v1 were trained with different settings \(optim.learning_rate\)"
    with pytest.raises(SystemExit, match=refused):
        campaign.merge_parts("Freeway-v1", "rainbow-minatar")
