"""`wpe report` on a real simulator store, with fake world-model rows pointing at copies of
the simulator's videos (a test of the report, not of a world model), checked in Chromium."""

from __future__ import annotations

import os
import shlex
import shutil
import sqlite3
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import pytest
from PIL import Image

from wpe.cli.main import main
from wpe.data.video import read_video, video_info
from wpe.errors import WpeError
from wpe.evaluation.agreement import agreement, display_spec
from wpe.evaluation.calibrate import calibrate, paired_cells
from wpe.evaluation.evaluate import EvalConfig, evaluate
from wpe.evaluation.store import EpisodeKey, EpisodeResult, ResultStore, StoreError
from wpe.report import html as report_html
from wpe.report import media, write_report

POLICIES = ("random:", "noise(0.5):random:")
WPE_ENV, WPE_REWARD = "worldmodel:fake", "classifier:fake"


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    """Meta-World rows of 2 policies x reach x 2 seeds; WPE rows on copies of their videos that
    call the first episode of 'random:' a success; one WPE reward error; one true video re-scored."""
    path = tmp_path_factory.mktemp("report") / "results.db"
    cfg = EvalConfig(policies=POLICIES, tasks=("reach-v3",), episodes=2, max_steps=16, batch_size=2)
    evaluate(cfg, path, progress=False)
    with ResultStore(path) as s:
        true = s.results(env="metaworld")
        assert len(true) == 4 and all(r.video for r in true)
        for i, r in enumerate(true):
            video = Path("videos", "fake", f"{i}.mp4")
            (path.parent / video).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(path.parent / r.video, path.parent / video)
            k = r.key
            success = r.success != (k.policy == "random:" and r.episode_index == 0)
            key = EpisodeKey(k.run_id, k.policy, k.task, k.seed, WPE_ENV, WPE_REWARD)
            s.record(EpisodeResult(key, r.episode_index, "ok", success, 0.8 if success else 0.1, str(video)))
        k = true[0].key
        s.record(
            EpisodeResult(
                EpisodeKey(k.run_id, k.policy, k.task, 1002, WPE_ENV, WPE_REWARD),
                2,
                "error",
                error="reward_error: RuntimeError: boom",
            )
        )
        s.record(
            EpisodeResult(
                EpisodeKey(k.run_id, k.policy, k.task, k.seed, "metaworld", WPE_REWARD),
                0,
                "ok",
                True,
                0.9,
                true[0].video,
            )
        )
    return path


class _Tags(HTMLParser):
    def __init__(self, text: str):
        super().__init__()
        self.tags: list[tuple[str, dict[str, str | None]]] = []
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))

    def __call__(self, name: str) -> list[dict[str, str | None]]:
        return [a for t, a in self.tags if t == name]


def test_report_shows_values_metrics_and_videos(store, tmp_path):
    out = tmp_path / "out"
    path = write_report(out, [store], WPE_ENV, WPE_REWARD, videos_per_task=2, title="<WPE> & co", n_boot=50)
    text = path.read_text()
    tags = _Tags(text)
    assert path == out / "report.html"
    assert "&lt;WPE&gt; &amp; co" in text and "<WPE>" not in text
    assert {r["data-policy"] for r in tags("tr") if "data-policy" in r} == set(POLICIES)

    with ResultStore(store) as s:
        result = agreement(s.outcomes(WPE_ENV, WPE_REWARD), s.outcomes("metaworld", "sim"), n_boot=50)
    assert result.wpe["random:", "reach-v3"] == 0.5
    for e in (result.pooled["mae"], result.pooled["bias"], result.bias_per_policy["random:"]):
        assert f"{e.value:.3f}" in text and f"[{e.low:.3f}, {e.high:.3f}]" in text
    # Per policy and per cell, the values' binomial intervals (two episodes per cell here).
    for p in POLICIES:
        e = result.true_policy[p]
        assert f'{e.value:.3f}<span class="ci">[{e.low:.3f}, {e.high:.3f}]</span>' in text
    c = result.true_interval["random:", "reach-v3"]
    assert f"true {c.value:.3f} ± {result.true_se['random:', 'reach-v3']:.3f} [{c.low:.3f}, {c.high:.3f}]" in text
    assert f"<code>{store.name}</code>" in text and "1000–1002 (3)" in text  # the store, and the WPE seeds
    assert str(store.parent) not in text  # its name only: no directory of the machine
    # Both ceilings under every scope, and the calibrated values of the paired rollouts.
    assert [r.get("class") for r in tags("tr")].count("ceiling") == 4  # pooled and reach-v3, two each
    e = result.ceiling["mae"]
    assert f"{e.value:.3f}<span" in text
    assert f"perfect model, {result.rollouts()} rollouts" in text
    cal = calibrate(paired_cells([store], (WPE_ENV, WPE_REWARD), ("metaworld", "sim")))
    ppi = cal.per_policy["random:"]["ppi++"]
    assert "<h2>Calibrated values</h2>" in text and f'{ppi.value:.3f}<span class="ci">[{ppi.low:.3f}' in text

    # Every link is relative and resolves inside the folder, so it survives being moved or zipped.
    links = [a["src"] for a in tags("img") + tags("video")]
    assert all(not Path(link).is_absolute() and ":" not in link and (out / link).is_file() for link in links)
    assert links[0] == "assets/scatter.png"
    videos = tags("video")
    assert len(videos) == 4 and all(v["src"].endswith(".webm") for v in videos)
    assert all(video_info(out / v["src"])["codec"] == "vp9" for v in videos)
    assert read_video(out / videos[0]["src"]).shape == read_video(store.parent / "videos/fake/0.mp4").shape
    # One clip per policy (each policy's first seed before any second one), both from the same start.
    starts = [f["data-start"] for f in tags("figure")]
    assert sorted(s.split("|")[0] for s in starts) == sorted(POLICIES) and all(s.endswith("|1000") for s in starts)
    assert text.count("classifier:fake</code>: <span") == 3  # 2 WPE verdicts, 1 on a re-scored true video


def test_no_machine_paths_in_the_report(store, tmp_path, monkeypatch):
    """Specs naming absolute paths (world-model run, classifier, BC checkpoints, videos) and a URL with
    credentials: every file of the report shows their display forms, and the plot has a panel per task."""
    env, reward = f"worldmodel:{tmp_path}/runs/world_model", f"classifier:{tmp_path}/rewards/reward.safetensors"
    bc = f"bc:{tmp_path}/ckpt/bc-3000.safetensors"
    policies = (bc, f"noise(0.3):{bc}", "http:http://user:secret@gpu-box:8000/act")
    tasks = ("drawer-open-v3", "push-v3", "reach-v3")
    video = tmp_path / "videos" / "0.mp4"  # stored as an absolute path, shown in the clips' captions
    video.parent.mkdir()
    shutil.copy(store.parent / "videos/fake/0.mp4", video)
    path = tmp_path / "stores" / "results.db"
    with ResultStore(path) as s:
        for i, policy in enumerate(policies):
            for j, task in enumerate(tasks):
                for seed in (1000, 1001):
                    for e, r in ((env, reward), ("metaworld", "sim")):
                        success = (i + j + seed + (e == env)) % 3 == 0
                        s.record(EpisodeResult(EpisodeKey("eval", policy, task, seed, e, r), seed - 1000, "ok",
                                               success, float(success), str(video)))  # fmt: skip
    figures, plot = [], report_html.scatter_plot  # the figure the report's plot was drawn from
    monkeypatch.setattr(report_html, "scatter_plot", lambda *a, **k: figures.append(plot(*a, **k)))
    out = tmp_path / "out"
    write_report(out, [path], env, reward, videos_per_task=1, n_boot=20)

    machine = [str(tmp_path), str(Path(__file__).resolve().parents[1])]
    files = [p for p in out.rglob("*") if p.is_file()]
    assert {p.suffix for p in files} >= {".html", ".png"}
    for p in files:
        data = p.read_bytes()
        assert not [m for m in machine if m.encode() in data], p
    text = (out / "report.html").read_text()
    assert "secret" not in text and "http://***@gpu-box:8000/act" in text
    shown = [
        "worldmodel:world_model",
        "classifier:reward.safetensors",
        "noise(0.3):bc:bc-3000.safetensors",
        "<code>results.db</code>",
        ": 0.mp4</span>",
        "reward.safetensors: classifier checkpoint not found",
    ]
    assert [x for x in shown if x not in text] == []
    (fig,) = figures
    assert [ax.get_title().split("\n")[0] for ax in fig.axes] == list(tasks)  # one panel per task
    (legend,) = fig.legends  # one legend, of the policies' display forms
    assert sorted(t.get_text() for t in legend.get_texts()) == sorted(display_spec(p) for p in policies)
    assert fig.get_suptitle().startswith("worldmodel:world_model vs metaworld")


def test_gif_when_no_vp9_encoder(store, tmp_path, monkeypatch):
    monkeypatch.setattr(media, "VIDEO_CODEC", "no-such-encoder")
    out = tmp_path / "out"
    tags = _Tags(write_report(out, [store], WPE_ENV, WPE_REWARD, videos_per_task=1, n_boot=10).read_text())
    assert not tags("video")
    gifs = [a["src"] for a in tags("img") if a["src"].endswith(".gif")]
    assert len(gifs) == 2
    with Image.open(out / gifs[0]) as gif:
        assert gif.n_frames == len(read_video(store.parent / "videos/fake/0.mp4"))


def test_missing_source_names_the_store_and_the_source(store, tmp_path, capsys):
    with pytest.raises(WpeError, match=r"results\.db.*'worldmodel:other'.*'classifier:fake'.*metaworld / sim"):
        write_report(tmp_path, [store], "worldmodel:other", WPE_REWARD)
    with pytest.raises(WpeError, match="no true episodes of env 'metaworld' with reward 'vlm'"):
        write_report(tmp_path, [store], WPE_ENV, WPE_REWARD, true_reward="vlm")
    args = ["report", "--wpe-env", WPE_ENV, "--wpe-reward", WPE_REWARD, "--out", str(tmp_path / "r")]
    assert main([*args, "--store", str(tmp_path / "missing.db")]) == 2
    assert "missing.db: no such results store" in capsys.readouterr().err
    assert not (tmp_path / "missing.db").exists()


def test_cli_writes_the_report(store, tmp_path, capsys):
    out = tmp_path / "r"
    assert (
        main(
            [
                "report",
                "--store",
                str(store),
                "--wpe-env",
                WPE_ENV,
                "--wpe-reward",
                WPE_REWARD,
                "--run-id",
                "eval",
                "--videos-per-task",
                "1",
                "--n-boot",
                "20",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert f"wrote {out / 'report.html'}" in capsys.readouterr().out
    assert len(_Tags((out / "report.html").read_text())("video")) == 2


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(_chromium() is None, reason="no chromium binary (CI installs Debian's `chromium`)")
def test_chromium_loads_the_plot_and_decodes_the_videos(store, tmp_path):
    out = tmp_path / "out"
    path = write_report(out, [store], WPE_ENV, WPE_REWARD, videos_per_task=2, n_boot=50)
    cmd = [
        _chromium(),
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        f"--user-data-dir={tmp_path / 'profile'}",
        "--virtual-time-budget=10000",
        "--dump-dom",
        path.as_uri(),
    ]
    dom = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=True).stdout
    tags = _Tags(dom)
    assert {r["data-policy"] for r in tags("tr") if "data-policy" in r} == set(POLICIES)
    assert [i.get("data-media") for i in tags("img")] == ["ok"]  # the scatter plot
    assert [v.get("data-media") for v in tags("video")] == ["ok"] * 4  # decoded: a first frame of each
    assert tags("body")[0].get("data-media") == "ok"


def _read_only_mount(directory: Path) -> list[str] | None:
    """A command prefix that runs a shell command with ``directory`` a read-only bind mount (root in a
    private mount namespace, the mount gone with the command), or None where that is not possible."""
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return None
    d = shlex.quote(str(directory))
    mount = f"mount --bind {d} {d} && mount -o remount,bind,ro {d} {d}"
    prefix = ["unshare", "-m", "sh", "-c", f'{mount} && exec "$@"', "-"]
    probe = subprocess.run([*prefix, "sh", "-c", f"! touch {d}/.probe 2>/dev/null"], capture_output=True)
    return prefix if probe.returncode == 0 and not (directory / ".probe").exists() else None


def test_read_only_store_is_read_and_left_as_it_was(store, tmp_path, capsys):
    media = tmp_path / "media"  # the store and its videos, as on read-only media
    shutil.copytree(store.parent, media)
    path = media / store.name
    files = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(media.rglob("*")) if p.is_file()}
    assert path in files and not [p for p in files if p.name.startswith(store.name + "-")]  # no -wal, -shm
    agree = ["--store", str(path), "--wpe-env", WPE_ENV, "--wpe-reward", WPE_REWARD, "--n-boot", "20"]
    out = tmp_path / "out"
    dirs = [media, *(p for p in media.rglob("*") if p.is_dir())]
    for p in files:
        p.chmod(0o444)
    for d in dirs:
        d.chmod(0o555)  # read-only for anyone but root (who ignores file modes)
    try:
        assert main(["compare", *agree]) == 0 and "| pooled |" in capsys.readouterr().out
        assert main(["report", *agree, "--videos-per-task", "1", "--out", str(out / "in-process")]) == 0
        # Truly read-only media, where the test may mount it so: compare and report in a subprocess.
        mount = _read_only_mount(media)
        if mount is not None:
            for cmd in (["compare", *agree], ["report", *agree, "--out", str(out / "mounted")]):
                run = subprocess.run(
                    [*mount, sys.executable, "-m", "wpe.cli.main", *cmd], capture_output=True, text=True
                )
                assert run.returncode == 0, run.stderr
            assert len(_Tags((out / "mounted" / "report.html").read_text())("video")) == 4
    finally:
        for d in dirs:
            d.chmod(0o755)
        for p in files:
            p.chmod(0o644)
    # Nothing was created, and every file is as it was, to the byte and the modification time.
    assert {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(media.rglob("*")) if p.is_file()} == files
    assert len(_Tags((out / "in-process" / "report.html").read_text())("video")) == 2
    with ResultStore(path, readonly=True) as s:  # a write through a read-only handle is refused
        assert len(s.results()) == 10
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            s._db.execute("DELETE FROM episodes")
        with pytest.raises(StoreError, match="opened read-only"):
            s.record(s.results()[0])
    with pytest.raises(StoreError, match="no such results store"):
        ResultStore(media / "missing.db", readonly=True)
    assert not (media / "missing.db").exists()


def test_the_report_says_which_tasks_carry_the_pooled_figure():
    """Two tasks at different levels, each ranked backwards: the section says the pooled figure is
    telling tasks apart, and marks the task the reward cannot judge."""
    rates = {("a", "easy"): (1.0, 0.75), ("b", "easy"): (0.875, 0.875), ("c", "easy"): (0.75, 1.0),
             ("a", "hard"): (0.25, 0.0), ("b", "hard"): (0.125, 0.125), ("c", "hard"): (0.0, 0.25)}  # fmt: skip
    eighths = {k: ([1.0] * round(8 * w) + [0.0] * (8 - round(8 * w)), [1.0] * round(8 * t) + [0.0] * (8 - round(8 * t)))
               for k, (t, w) in rates.items()}  # fmt: skip
    result = agreement({k: w for k, (w, _) in eighths.items()}, {k: t for k, (_, t) in eighths.items()}, n_boot=20)
    section = report_html._shares(result, blind=["hard"])
    tags = _Tags(section)
    assert "<h2>Which tasks carry the pooled figure</h2>" in section
    assert "<b>0.543</b> over every (policy, task) cell; <b>-1.000</b> within tasks" in section
    assert "Most of the pooled figure is telling tasks apart" in section
    assert [r.get("class") for r in tags("tr")[1:]] == [None, "ceiling"]  # the blind task's row is greyed
    assert "<code>hard</code></td><td>0.25</td>" in section and '<span class="bad">blind</span>' in section
    assert report_html._shares(agreement({("a", "x"): [1.0]}, {("a", "x"): [0.0]}, n_boot=5), blind=[]) == ""
