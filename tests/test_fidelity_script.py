"""`benchmarks/fidelity.py` resumes an interrupted run and joins several result files."""
from __future__ import annotations

import json

import pytest

from scripts import benchmark



def _script():
    return benchmark("fidelity")


CONFIG = {"sampled": 2, "edges": ["corner_touch"], "steps": 100, "nudged": 3,
          "state_nudged": 3, "yardstick": 10.0, "floor": 1e-9, "substep_rtol": 1e-12}


def _row(task, body, fast_div=1e-11):
    return {"task": task, "body": body, "fast_div": fast_div, "nudged_div": 2e-11, "ratio": 0.5,
            "passes": True, "first_step_over": None, "exact_div": 0.0, "overflow": False,
            "state_nudged_div": 1e-3, "substep_pos": 1e-16, "substep_vel": 1e-13,
            "substep_force": 1e-16, "contact_states": 100, "steps": 100}


def _written(path, tasks, date="20261224-130000"):
    path.write_text(json.dumps({
        "date": date, "config": {"tasks": tasks, **CONFIG},
        "seconds": {**{t: {"wall": 60.0} for t in tasks}, "total": 60.0 * len(tasks)},
        "rows": [_row(t, b) for t in tasks for b in ("a", "b")]}))


def _fresh(tasks):
    return {"date": "20261224-140000", "config": {"tasks": tasks, **CONFIG},
            "seconds": {}, "rows": []}


def test_a_resumed_run_keeps_the_finished_tasks_and_only_those(tmp_path):
    fid = _script()
    out = tmp_path / "f.json"
    _written(out, ["Walker-v0", "Carrier-v0"])
    result = _fresh(["Walker-v0", "Carrier-v0", "Pusher-v0"])
    done = fid._resume(out, result)
    assert done == {"Walker-v0", "Carrier-v0"}
    assert [r["task"] for r in result["rows"]] == ["Walker-v0"] * 2 + ["Carrier-v0"] * 2
    assert result["seconds"]["total"] == 120.0
    assert result["resumed_from"] == ["20261224-130000"]
    assert fid._resume(tmp_path / "none.json", _fresh(["Walker-v0"])) == set()


def test_a_resumed_run_refuses_other_settings_or_a_corrupt_file(tmp_path):
    fid = _script()
    out = tmp_path / "f.json"
    _written(out, ["Walker-v0"])
    other = _fresh(["Walker-v0"])
    other["config"]["nudged"] = 5
    with pytest.raises(SystemExit, match="other settings"):
        fid._resume(out, other)
    out.write_text('{"rows": [')
    with pytest.raises(SystemExit, match="not a fidelity result"):
        fid._resume(out, _fresh(["Walker-v0"]))
    assert out.read_text() == '{"rows": ['          # never overwritten


def test_markdown_joins_several_files_and_sums_up_each_task(tmp_path, capsys):
    fid = _script()
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    _written(a, ["Walker-v0"])
    d = json.loads(a.read_text())
    d["rows"][1].update(fast_div=3e-9, ratio=150.0, passes=False, first_step_over=40)
    a.write_text(json.dumps(d))
    _written(b, ["Carrier-v0"])
    fid.main(["--markdown", f"{a},{b}"])
    short, _, long = capsys.readouterr().out.partition("\n\n")
    short, long = short.splitlines()[2:], long.splitlines()[2:]
    assert short[0].startswith("| Walker-v0 | 3.0e-09 (b) | 2.0e-11 | 1.5e+02 (b) "
                               "| 1 of 2 (**not** b) | all 2 |")
    assert short[1].startswith("| Carrier-v0 | 1.0e-11 (a) | 2.0e-11 | 0.5 (a) | all 2 |")
    assert short[1].endswith("| 200 / 200 |")
    assert [line.split(" | ")[0] for line in long] == ["| Walker-v0"] * 2 + ["| Carrier-v0"] * 2
    assert "**no** (step 40)" in long[1]
