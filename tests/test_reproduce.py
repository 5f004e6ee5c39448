"""`wpe reproduce`: the recipe's settings per work dir, its stages' products and where they are kept.

The stages themselves are the commands the other tests cover (collect, train-codec, train, evaluate,
replay, train-reward); here they are stood in for, and what is checked is what each is asked to do,
which stages run, and what moves between a work dir and a products dir."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

import wpe.reproduce
from wpe import torch_utils
from wpe.cli.main import main
from wpe.policies.suite import SUITE_DIR, SuiteError
from wpe.reproduce import (
    CODEC_STEPS,
    FINAL,
    PACKED,
    PRODUCTS,
    SHIPPED,
    STAGES,
    WARM_CODEC_STEPS,
    WARM_WORLD_MODEL_STEPS,
    WORLD_MODEL_STEPS,
    fix_recipe,
    pack,
    reproduce,
)


def _make(path) -> None:
    """What a stage leaves at its product's path: a directory, or a file for the classifier."""
    path = Path(path)
    if path.suffix == ".safetensors":
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("weights")
    else:
        path.mkdir(parents=True)
        (path / "made").write_text(path.name)


@pytest.fixture
def stand_ins(monkeypatch):
    """Every stage stood in for by one that leaves its product and says so; the pack too."""
    ran: list[str] = []
    for name, (marker, needs, _) in STAGES.items():

        def run(work, name=name, marker=marker):
            ran.append(name)
            if not marker.endswith(".done"):
                _make(work / marker)

        monkeypatch.setitem(STAGES, name, (marker, needs, run))
    monkeypatch.setattr(wpe.reproduce, "pack", lambda work, out: ran.append("pack") or out)
    return ran


def test_a_products_dir_keeps_each_finished_stage_and_a_new_work_dir_takes_them(tmp_path, stand_ins):
    products = tmp_path / "products"
    first = tmp_path / "first"
    assert reproduce(first, tmp_path / "suite", fovy=25.0, goal_marker=0.05, products=products) == tmp_path / "suite"
    assert stand_ins == [*STAGES, "pack"]  # everything, in recipe order
    for name in PRODUCTS:
        marker = STAGES[name][0]
        assert (products / marker).exists() and not (products / f"{marker}.partial").exists(), name
    assert not (products / "data.done").exists()  # data sets are remade where needed, not kept
    assert json.loads((products / "recipe.json").read_text()) == fix_recipe(first)

    # A lost machine: a new work dir takes the products and the recipe they were made with, and
    # remakes nothing, not even the data sets, since every stage that reads them is complete.
    stand_ins.clear()
    second = tmp_path / "second"
    assert reproduce(second, tmp_path / "suite", products=products) == tmp_path / "suite"
    assert stand_ins == ["pack"]
    assert fix_recipe(second)["render"] == {"fovy": 25.0, "goal_marker": 0.05}
    assert (second / "exports" / "world_model_bc" / "made").read_text() == "world_model_bc"

    # Lost after the first fine-tune: only what the rest needs is remade (the codec's data, say, is not).
    for name in ("world_model_failures", "world_model_bc", "reward", "truth"):
        path = products / STAGES[name][0]
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    stand_ins.clear()
    reproduce(tmp_path / "third", tmp_path / "suite", products=products)
    assert stand_ins == [
        "data",
        "reward_data",
        "failure_data",
        "world_model_failures",
        "reward_bc",
        "world_model_bc",
        "replays",
        "reward_val",
        "reward",
        "truth",
        "pack",
    ]
    assert all((products / STAGES[s][0]).exists() for s in PACKED)

    # Named stages run if incomplete, whatever is complete around them.
    shutil.rmtree(tmp_path / "third" / "codec")
    shutil.rmtree(products / "codec")
    stand_ins.clear()
    reproduce(tmp_path / "third", tmp_path / "suite", ["codec", "reward"], products=products)
    assert stand_ins == ["codec", "pack"]


def test_the_pack_ships_the_distilled_student_not_its_teacher(tmp_path):
    work, out = tmp_path / "work", tmp_path / "suite"
    for name in PACKED + (FINAL,):
        _make(work / STAGES[name][0])
    suite = pack(work, out)
    assert (suite / "world_model" / "made").read_text() == STAGES["distill"][0].split("/")[-1] == SHIPPED
    assert (suite / "reward.safetensors").read_text() == "weights" and (suite / "policies" / "made").is_file()
    assert (suite / "made").read_text() == "truth"  # the truth's files sit at the suite's top
    assert json.loads((suite / "suite.json").read_text())["policies"] == wpe.reproduce.POLICIES


def test_a_products_dir_serves_one_recipe(tmp_path, stand_ins):
    products = tmp_path / "products"
    reproduce(tmp_path / "a", tmp_path / "suite", ["data"], fovy=25.0, products=products)
    with pytest.raises(SuiteError, match=f"{products}: its products were made rendering .* {{'fovy': 25.0}} in"):
        reproduce(tmp_path / "b", tmp_path / "suite", ["data"], fovy=30.0, products=products)
    assert not (tmp_path / "b" / "recipe.json").exists()
    reproduce(tmp_path / "c", tmp_path / "suite", ["data"], fovy=30.0)  # a work dir of another recipe
    with pytest.raises(
        SuiteError, match="made rendering .* 25.0.* not .* 30.0.* as .*c's stages; use another --products"
    ):
        reproduce(tmp_path / "c", tmp_path / "suite", ["data"], products=products)
    with pytest.raises(SuiteError, match="not {'fovy': 25.0} in .* warm-started from"):
        fix_recipe(tmp_path / "a", warm_start=str(SUITE_DIR / "world_model"))


def test_a_warm_start_starts_the_codec_and_world_model_from_its_run(tmp_path, monkeypatch):
    import wpe.training.checkpoint
    import wpe.training.codec
    import wpe.training.world_model

    seen = {}
    monkeypatch.setattr(
        wpe.training.codec, "train_codec", lambda data, out, cfg: seen.setdefault("codec", cfg) and _make(out)
    )
    monkeypatch.setattr(wpe.training.world_model, "train", lambda *a, **k: seen.setdefault(a[2].name, a))
    monkeypatch.setattr(wpe.training.checkpoint, "export_run", lambda run, out, dtype: _make(out))
    with pytest.raises(Exception, match="config.json"):  # refused at once, not at the codec stage
        reproduce(tmp_path / "bad", tmp_path / "suite", ["codec"], warm_start=str(tmp_path))
    work, products = tmp_path / "work", tmp_path / "products"
    start = str(SUITE_DIR / "world_model")
    reproduce(
        work, tmp_path / "suite", ["codec", "world_model", "world_model_tuned"], warm_start=start, products=products
    )
    # the run is copied in, so that neither the work dir nor the products depend on where it was
    assert (work / "warm_start" / "config.json").is_file() and (products / "warm_start" / "config.json").is_file()
    assert seen["codec"].init_from == str(work / "warm_start" / "codec") and seen["codec"].steps == WARM_CODEC_STEPS
    data, codec, run, cfg = seen["world_model_train"][:4]
    assert (codec, cfg.init_from, cfg.steps) == (str(work / "codec"), str(work / "warm_start"), WARM_WORLD_MODEL_STEPS)
    data, codec, run, cfg = seen["world_model_tuned_train"][:4]  # a fine-tune: its start's own codec
    assert (codec, cfg.init_from, cfg.steps) == ("", str(work / "exports" / "world_model"), 1500)
    assert fix_recipe(work)["warm_start"] == start
    seen.clear()  # from scratch, the codec and the world model get the full schedules
    reproduce(scratch := tmp_path / "scratch", tmp_path / "suite", ["codec", "world_model"])
    assert (seen["codec"].init_from, seen["codec"].steps) == (None, CODEC_STEPS)
    data, codec, run, cfg = seen["world_model_train"][:4]
    assert (codec, cfg.init_from, cfg.steps) == (str(scratch / "codec"), None, WORLD_MODEL_STEPS)
    assert not (scratch / "warm_start").exists()


def test_a_reproduce_work_dir_keeps_the_render_of_its_first_call(tmp_path, monkeypatch):
    import wpe.collect

    work = tmp_path / "goal"
    seen = []
    monkeypatch.setattr(wpe.collect, "collect", lambda cfg, out: seen.append(cfg))
    monkeypatch.setattr(wpe.reproduce, "write_truth", lambda *a: None)
    assert reproduce(work, tmp_path / "suite", ["data"], fovy=25.0, goal_marker=0.05) is None
    assert (seen[0].fovy, seen[0].goal_marker) == (25.0, 0.05)  # the stages render as asked
    monkeypatch.setattr(wpe.reproduce, "evaluate", lambda cfg, store: seen.append(cfg))
    reproduce(work, tmp_path / "suite", ["truth"])  # a resume without flags keeps the render
    assert (seen[1].fovy, seen[1].goal_marker) == (25.0, 0.05)
    with pytest.raises(SuiteError, match="not {'goal_marker': 0.05} in"):
        fix_recipe(work, fovy=40.0)


@pytest.mark.parametrize("native, precision", [(True, "bf16"), (False, "fp32"), (None, "bf16")])
def test_reproduce_trains_in_the_precision_its_work_dir_fixed(tmp_path, monkeypatch, native, precision):
    import wpe.reward.classifier
    import wpe.rollout.replay
    import wpe.training.checkpoint
    import wpe.training.codec
    import wpe.training.distill
    import wpe.training.world_model

    monkeypatch.setattr(torch_utils, "native_cpu_bf16", lambda: native)
    monkeypatch.setattr(torch_utils, "resolve_device", lambda name: torch_utils.torch.device("cpu"))
    seen = {}
    monkeypatch.setattr(
        wpe.training.codec, "train_codec", lambda data, out, cfg: seen.setdefault("codec", cfg) and _make(out)
    )
    monkeypatch.setattr(
        wpe.training.world_model, "train", lambda *a, **k: seen.setdefault(a[2].name.removesuffix("_train"), a[3])
    )
    monkeypatch.setattr(wpe.training.checkpoint, "export_run", lambda run, out, dtype: _make(out))
    monkeypatch.setattr(
        wpe.rollout.replay, "replay_dataset", lambda *a, sampler, **k: seen.setdefault("replay", sampler)
    )
    monkeypatch.setattr(
        wpe.reward.classifier, "train_classifier", lambda d, o, cfg, **k: seen.setdefault("reward", cfg)
    )
    monkeypatch.setattr(
        wpe.training.distill, "distill", lambda teacher, data, out, cfg: seen.setdefault("distill", cfg)
    )
    stages = [
        "codec",
        "world_model",
        "world_model_tuned",
        "world_model_failures",
        "world_model_bc",
        "replays",
        "reward",
        "distill",
    ]
    work = tmp_path / "work"
    reproduce(work, tmp_path / "suite", stages)  # auto: bf16 unless this CPU emulates it
    assert {seen["codec"].precision, seen["replay"].precision} == {precision}
    runs = ("world_model", "world_model_tuned", "world_model_failures", "world_model_bc")
    assert {seen[run].precision for run in runs} == {precision}
    assert seen["reward"].bf16 == (precision == "bf16")
    assert (seen["distill"].precision, seen["distill"].steps) == (precision, 1)  # the student learns in it too
    other = "fp32" if precision == "bf16" else "bf16"
    with pytest.raises(SuiteError, match=f"in {precision}, not the default render in {other}; use another --work"):
        reproduce(work, tmp_path / "suite", stages, precision=other)
    assert (
        fix_recipe(work, precision=precision)
        == fix_recipe(work)
        == {"render": {}, "precision": precision, "warm_start": None}
    )
    cli = tmp_path / "cli"  # the command line asks for a precision
    main(["reproduce", "--work", str(cli), "--stages", "codec", "--precision", other])
    assert json.loads((cli / "recipe.json").read_text()) == {"render": {}, "precision": other, "warm_start": None}


def test_a_reproduce_work_dir_from_before_recipe_json_keeps_its_render_and_bf16(tmp_path):
    old = tmp_path / "old"
    (old / "data").mkdir(parents=True)
    with pytest.raises(SuiteError, match="with the default render in bf16"):
        fix_recipe(old, goal_marker=0.05)
    with pytest.raises(SuiteError, match="in bf16, not the default render in fp32"):
        fix_recipe(old, precision="fp32")
    assert fix_recipe(old) == fix_recipe(old, fovy=40.0) == {"render": {}, "precision": "bf16", "warm_start": None}
    (new := tmp_path / "new").mkdir()
    with pytest.raises(ValueError, match="precision must be 'auto', 'bf16' or 'fp32', got 'fp16'"):
        fix_recipe(new, precision="fp16")
    assert not (new / "recipe.json").exists()
    goal = tmp_path / "goal"  # a work dir of 2026-12-22: its render in render.json
    goal.mkdir()
    (goal / "render.json").write_text(json.dumps({"fovy": 25.0, "goal_marker": 0.05}))
    assert fix_recipe(goal)["render"] == {"fovy": 25.0, "goal_marker": 0.05}
