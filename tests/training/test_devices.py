"""One device rule for every command (``--device auto|cpu|cuda|cuda:N``), the device recorded in a
run's settings and checked on resume, and the process group of a torchrun job on a GPU machine;
the CUDA side faked where the CPU cannot run it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from datetime import timedelta

import pytest
import torch
import torch.distributed as dist

from tiny_runs import TINY, tiny_train_config
from wpe import torch_utils
from wpe.cli.main import build_parser
from wpe.errors import WpeError
from wpe.torch_utils import resolve_device
from wpe.training import distributed
from wpe.training.config import TrainingError
from wpe.training.world_model import ensure_trained, train


def test_auto_and_cuda_are_the_local_ranks_gpu(four_gpus, monkeypatch):
    monkeypatch.setenv("LOCAL_RANK", "2")
    assert resolve_device("auto") == resolve_device(None) == resolve_device("cuda") == torch.device("cuda", 2)
    assert resolve_device("cuda:1") == torch.device("cuda", 1)  # an explicit index wins
    assert resolve_device("cpu") == torch.device("cpu")
    assert torch.backends.cuda.matmul.allow_tf32
    monkeypatch.delenv("LOCAL_RANK")
    assert resolve_device("auto") == torch.device("cuda", 0)  # one process, not under torchrun


def test_more_ranks_than_gpus_and_bad_names_are_clear_errors(four_gpus, monkeypatch):
    monkeypatch.setenv("LOCAL_RANK", "5")
    with pytest.raises(WpeError, match=r"LOCAL_RANK 5 .* 4 GPU"):
        resolve_device("auto")
    with pytest.raises(WpeError, match=r"cuda:7: this machine has 4 GPU"):
        resolve_device("cuda:7")
    with pytest.raises(WpeError, match=r"expected auto\|cpu\|cuda\|cuda:N"):
        resolve_device("gpu")


def test_bf16_on_a_cpu_without_native_bf16_warns_once_per_process(monkeypatch):
    """Emulated bf16 is several times slower than fp32 (an AVX2-only host): say so at the first use."""
    for native, warns in ((False, 1), (True, 0), (None, 0)):
        monkeypatch.setattr(torch_utils, "native_cpu_bf16", lambda native=native: native)
        torch_utils._warn_if_bf16_emulated.cache_clear()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            with torch_utils.bf16_autocast("cpu", enabled=False):  # fp32 asked: nothing to say
                pass
            for _ in range(3):
                with torch_utils.bf16_autocast("cpu"):
                    assert torch.is_autocast_enabled("cpu")
        assert [str(w.message).split(" (")[0] for w in caught] == ["bf16 on this CPU"] * warns
        # auto: fp32 only where bf16 would be emulated; an explicit precision stays
        auto = torch_utils.resolve_precision("auto", "cpu")
        assert auto == ("fp32" if native is False else "bf16")
        assert torch_utils.resolve_precision("auto", "cuda") == torch_utils.resolve_precision("bf16", "cpu") == "bf16"
    torch_utils._warn_if_bf16_emulated.cache_clear()


def test_without_cuda_auto_is_the_cpu_and_cuda_an_error(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(WpeError, match="CUDA is not available"):
        resolve_device("cuda")


@pytest.mark.parametrize("cuda", [True, False])
def test_the_process_group_has_both_backends_and_a_long_wait_for_encoding(cuda, monkeypatch):
    calls: dict = {}
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    monkeypatch.setattr(torch.cuda, "set_device", lambda i: calls.setdefault("gpu", i))
    monkeypatch.setattr(dist, "init_process_group", lambda backend, **kw: calls.setdefault("backend", backend))
    monkeypatch.setattr(dist, "get_rank", lambda: 1)
    monkeypatch.setattr(dist, "get_world_size", lambda: 2)
    monkeypatch.setattr(dist, "new_group", lambda **kw: calls.setdefault("wait", kw) and "wait-group")
    monkeypatch.setattr(dist, "barrier", lambda group=None: calls.setdefault("barrier", group))
    dd = distributed.init_distributed()
    assert (dd.rank, dd.world) == (1, 2)
    # NCCL alone takes no CPU tensor (the finite-loss flag of a CPU run, object gathers)
    assert calls["backend"] == ("cpu:gloo,cuda:nccl" if cuda else "gloo")
    assert calls.get("gpu") == (1 if cuda else None)
    # NCCL's default is 10 minutes; rank 0 may encode the dataset's latents for hours meanwhile
    assert calls["wait"]["backend"] == "gloo" and calls["wait"]["timeout"] >= timedelta(hours=6)
    dd.wait()
    assert calls["barrier"] == "wait-group"


def _cfg(**kw):
    return tiny_train_config(**{"steps": 1, "clip_length": 4, "frame_skip": 2, "ckpt_every": 1, **kw})


def test_a_run_records_its_device_and_resumes_only_on_that_kind(grid_data, identity_codec, tmp_path):
    run = tmp_path / "run"
    train(grid_data, identity_codec, run, _cfg(device="auto"), cache_dir=None, progress=False)
    config = json.loads((run / "config.json").read_text())
    assert config["train"]["device"] == "cpu"  # what auto resolved to, not the request

    train(grid_data, identity_codec, run, _cfg(steps=2, device="cpu"), resume=True, cache_dir=None, progress=False)
    config["train"]["device"] = "cuda"  # as a GPU run records it
    (run / "config.json").write_text(json.dumps(config))
    with pytest.raises(TrainingError, match=r"trained on cuda and would resume on cpu.*--device cuda"):
        train(grid_data, identity_codec, run, _cfg(steps=3, device="cpu"), resume=True, cache_dir=None, progress=False)
    del config["train"]["device"]  # a run from before the device was recorded: trained on the CPU
    (run / "config.json").write_text(json.dumps(config))
    train(grid_data, identity_codec, run, _cfg(steps=3, device="cpu"), resume=True, cache_dir=None, progress=False)


def test_a_study_resumes_its_run_when_asked_for_auto(grid_data, identity_codec, tmp_path):
    run = tmp_path / "run"
    ensure_trained(grid_data, identity_codec, run, _cfg(), cache_dir=None, progress=False)
    # recorded "cpu", asked "auto": the same device, not a recipe that differs
    assert ensure_trained(grid_data, identity_codec, run, _cfg(steps=2), cache_dir=None, progress=False)["steps"] == 2


@pytest.mark.parametrize(
    "argv",
    [
        "train --data d --codec c --out o",
        "train-codec --data d --out o",
        "train-policy --data d --out o",
        "train-reward --data d --out o.safetensors",
        "replay --run r --data d --out o",
        "fidelity --run r --data d",
        "study data-size --data d --codec c --out o",
        "study action-encoding --out o",
    ],
)
def test_every_command_takes_the_device_flag(argv):
    parser = build_parser()
    assert parser.parse_args(argv.split()).device == "auto"
    assert parser.parse_args([*argv.split(), "--device", "cuda:1"]).device == "cuda:1"


@pytest.mark.slow
def test_two_process_ddp_stops_every_rank_together_on_a_non_finite_loss(grid_data, identity_codec, tmp_path):
    """The finite-loss check all-reduces its flag on the group `init_distributed` makes, as on GPUs."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29533",
           "-m", "wpe.cli.main", "train", "--data", str(grid_data), "--codec", str(identity_codec),
           "--out", str(tmp_path / "ddp"), "--steps", "20", "--batch-size", "2", "--clip-length", "4",
           "--precision", "fp32", "--lr", "1e30", "--ckpt-every", "100", "--val-every", "100",
           "--model", json.dumps(TINY), "--no-cache", "--device", "auto"]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    # both ranks saw the same verdict at the same step and stopped (none hung in a collective)
    stops = [line for line in proc.stderr.splitlines() if "stopped before the update" in line]
    assert len(stops) == 2 and len({s.split(" at step ")[1].split(";")[0] for s in stops}) == 1, proc.stderr[-3000:]
