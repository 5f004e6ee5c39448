"""Start images in the WorldGym harness's layout: tasks, trials, instructions and clear refusals."""

import json
import sqlite3
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from wpe.evaluation.starts import StartImages, StartsError


def trial(root, name, instruction="put the carrot on the plate", size=(40, 30), value=0):
    root.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((*size, 3), value, np.uint8)).save(root / f"{name}.png")
    (root / f"{name}.json").write_text(json.dumps({"instruction": instruction, "partial_credit_criteria": "x"}))


def test_tasks_are_folders_and_episodes_cycle_through_their_trials_in_name_order(tmp_path):
    trial(tmp_path / "carrot", "b", value=20)
    trial(tmp_path / "carrot", "a", value=10)
    trial(tmp_path / "kitchen" / "eggplant", "t0", "put the eggplant in the pot", value=30)
    starts = StartImages(tmp_path)
    assert sorted(starts.tasks) == ["carrot", "kitchen/eggplant"]
    assert [starts.trial("carrot", i).image.name for i in range(3)] == ["a.png", "b.png", "a.png"]
    assert starts.trial("kitchen/eggplant", 5).instruction == "put the eggplant in the pot"
    frame = starts.frame("carrot", 1, 64, 48)
    assert frame.shape == (64, 48, 3) and frame.dtype == np.uint8 and (frame == 20).all()
    with pytest.raises(StartsError, match=r"no task 'plate'; its tasks are \['carrot', 'kitchen/eggplant'\]"):
        starts.trial("plate", 0)


def test_bad_start_directories_are_refused_naming_the_file(tmp_path):
    with pytest.raises(StartsError, match="nowhere: no such directory"):
        StartImages(tmp_path / "nowhere")
    with pytest.raises(StartsError, match="no start images"):
        StartImages(tmp_path)
    trial(tmp_path / "t", "a")
    (tmp_path / "t" / "a.json").unlink()
    with pytest.raises(StartsError, match=r"a.json: missing; every start image needs its JSON"):
        StartImages(tmp_path)
    (tmp_path / "t" / "a.json").write_text("{not json")
    with pytest.raises(StartsError, match="a.json: not JSON"):
        StartImages(tmp_path)
    (tmp_path / "t" / "a.json").write_text(json.dumps({"instruction": " "}))
    with pytest.raises(StartsError, match="a.json: expected an object with a non-empty string 'instruction'"):
        StartImages(tmp_path)
    (tmp_path / "t" / "a.json").write_text(json.dumps({"instruction": "go"}))
    (tmp_path / "t" / "a.png").write_bytes(b"not a png")
    with pytest.raises(StartsError, match="a.png: not a readable image"):
        StartImages(tmp_path).frame("t", 0, 8, 8)


def test_a_trials_partial_credit_criterion_is_read_as_the_harness_reads_it(tmp_path):
    for name, criterion in [("a", "the carrot is lifted"), ("b", None), ("c", "")]:
        trial(tmp_path / "carrot", name)
        (tmp_path / "carrot" / f"{name}.json").write_text(
            json.dumps({"instruction": "put the carrot on the plate", "partial_credit_criteria": criterion})
        )
    trial(tmp_path / "sink", "d")  # the helper's criterion "x"
    starts = StartImages(tmp_path)
    assert [starts.trial("carrot", i).partial_criterion for i in range(3)] == ["the carrot is lifted", None, None]
    assert starts.criteria() == {"carrot/a.png": "the carrot is lifted", "sink/d.png": "x"}
    for bad in (" ", ["lifted"]):
        (tmp_path / "sink" / "d.json").write_text(json.dumps({"instruction": "go", "partial_credit_criteria": bad}))
        with pytest.raises(StartsError, match=r"d.json: 'partial_credit_criteria' must be a text .* got "):
            StartImages(tmp_path)


def test_each_trial_is_judged_under_its_own_rubric_and_no_verdict_under_another(mw_run, tmp_path, capsys):
    """WorldGym's layout: trial a has a partial-credit criterion, b none. Every reply scores 0.5, a
    partial success under a's rubric (threshold 0.5) and, read as WorldGym reads it, 0 under b's."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "reward"))
    from reward_helpers import FakeVLM, serve

    from wpe.cli.main import main
    from wpe.evaluation.store import ResultStore

    tasks = tmp_path / "tasks"
    for name, value in (("a", 100), ("b", 150)):
        trial(tasks / "reach", name, "reach the goal", size=(64, 64), value=value)
    (tasks / "reach" / "b.json").write_text(json.dumps({"instruction": "reach the goal"}))
    store, cache = tmp_path / "s.db", tmp_path / "verdicts.sqlite"
    argv = ["evaluate", "--env", f"worldmodel:{mw_run['run']}", "--starts", str(tasks), "--episodes", "2",
            "--max-steps", "8", "--precision", "fp32", "--policy", "random:", "--store", str(store)]  # fmt: skip
    with serve(FakeVLM(models={"live", "again"}, script=[("answers", ["Final Score: 0.5"] * 5)] * 4)) as fake:
        live, again = (f"vlm[worldgym,threshold=0.5]:{m}@{fake.url}" for m in ("live", "again"))
        assert main([*argv, "--reward", live, "--judge-cache", str(cache)]) == 0
        rescore = ["rescore", "--store", str(store), "--from-reward", live, "--reward", again]
        assert main(rescore) == 0
        prompts = [fake.prompt(i) for i in range(4)]
    partial, binary = '0.5 = Partial: "x" achieved BUT', 'Score rubric:\n0 = Failure: instruction "reach the goal"'
    for a, b in (prompts[:2], prompts[2:]):  # episode i starts from trial i: a, then b
        assert partial in a and binary not in a and binary in b and "Partial" not in b
    with ResultStore(store) as s:
        for reward in (live, again):
            rows = s.results(reward=reward)
            assert [(r.episode_index, r.success, r.score) for r in rows] == [(0, True, 0.5), (1, False, 0.0)]
        assert s.run_settings("eval", f"worldmodel:{mw_run['run']}", again)["partial_criteria"] == {"reach/a.png": "x"}
    with sqlite3.connect(cache) as db:
        details = [json.loads(v)["detail"] for (v,) in db.execute("SELECT verdict FROM verdicts")]
    assert sorted(d.get("partial_criterion", "") for d in details) == ["", "x"]

    # Trial a's criterion changes: its stored verdicts are not reused, by a resumed run nor a rescore.
    (tasks / "reach" / "a.json").write_text(
        json.dumps({"instruction": "reach the goal", "partial_credit_criteria": "y"})
    )
    capsys.readouterr()
    assert main([*argv, "--reward", live]) == 2
    assert "started with other settings" in capsys.readouterr().err
    assert main(rescore) == 2
    err = capsys.readouterr().err
    assert f"has verdicts of {again} judged under other partial-credit criteria" in err and "['reach/a.png']" in err
