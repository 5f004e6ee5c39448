"""What a judge is given of a stored rollout, against a real chat-completions server on loopback: a
rescore sees exactly the frames the live judge of `wpe evaluate` saw (the rollout's own frames, kept
losslessly beside the lossy mp4), and the paper's judge sees the mp4 in both, as the authors judged
their saved videos."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "reward"))
from reward_helpers import FakeVLM, serve  # noqa: E402

from wpe.cli.main import main  # noqa: E402
from wpe.data.video import read_video  # noqa: E402
from wpe.evaluation.evaluate import FRAMES, rollout_file  # noqa: E402
from wpe.evaluation.store import ResultStore  # noqa: E402
from wpe.reward.vlm import VLMReward  # noqa: E402

EPISODES = 2


def _evaluate(store: Path, reward: str) -> list[str]:
    return ["evaluate", "--env", "metaworld", "--tasks", "reach-v3", "--policy", "random:", "--episodes",
            str(EPISODES), "--max-steps", "8", "--reward", reward, "--store", str(store)]  # fmt: skip


def _judged(monkeypatch) -> list[np.ndarray]:
    """The frames every VLM judgement is given, in order."""
    seen: list[np.ndarray] = []
    judge = VLMReward.judge

    def spy(self, frames, *args, **kwargs):
        seen.append(np.array(frames))
        return judge(self, frames, *args, **kwargs)

    monkeypatch.setattr(VLMReward, "judge", spy)
    return seen


def _same(a: list[np.ndarray], b: list[np.ndarray]) -> bool:
    return len(a) == len(b) == EPISODES and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_a_rescore_judges_exactly_the_frames_the_live_judge_saw(tmp_path, monkeypatch):
    judged, store = _judged(monkeypatch), tmp_path / "s.db"
    with serve(FakeVLM(models={"live", "again", "old"})) as fake:
        assert main(_evaluate(store, f"vlm:live@{fake.url}")) == 0
        rescore = ["rescore", "--store", str(store), "--from-reward", f"vlm:live@{fake.url}"]
        assert main([*rescore, "--reward", f"vlm:again@{fake.url}"]) == 0
        live, again = judged[:EPISODES], judged[EPISODES:]
        assert _same(live, again)  # so the same images went out, and the same verdicts came back
        assert [fake.images(i) for i in range(EPISODES)] == [fake.images(i) for i in range(EPISODES, 2 * EPISODES)]
        with ResultStore(store) as s:
            rows = s.results(reward=f"vlm:live@{fake.url}")
        # Those are the rendered frames, exactly, from their lossless copy; the mp4 (H.264 4:2:0) is not.
        lossless = [read_video(store.parent / rollout_file(r.key, 0, FRAMES, store.parent)) for r in rows]
        mp4s = [read_video(store.parent / r.video) for r in rows]
        assert _same(lossless, live) and not any(np.array_equal(m, x) for m, x in zip(mp4s, live, strict=True))

        # A store from before the lossless copies were kept is judged from its mp4s, as it was.
        shutil.rmtree(store.parent / FRAMES)
        assert main([*rescore, "--reward", f"vlm:old@{fake.url}"]) == 0
        assert _same(judged[2 * EPISODES :], mp4s)


def test_the_paper_judge_sees_the_mp4_in_evaluate_and_in_a_rescore_with_its_own_n(tmp_path, monkeypatch):
    judged, store = _judged(monkeypatch), tmp_path / "s.db"
    with serve(FakeVLM(models={"live", "again"})) as fake:
        assert main(_evaluate(store, f"vlm[paper]:live@{fake.url}")) == 0
        rescore = ["rescore", "--store", str(store), "--from-reward", f"vlm[paper]:live@{fake.url}"]
        assert main([*rescore, "--reward", f"vlm[paper]:again@{fake.url}", "--n", "3"]) == 0
        assert [q["body"]["n"] for q in fake.requests] == [5] * EPISODES + [3] * EPISODES
        assert [fake.images(i) for i in range(EPISODES)] == [fake.images(i) for i in range(EPISODES, 2 * EPISODES)]
    with ResultStore(store) as s:
        mp4s = [read_video(store.parent / r.video) for r in s.results(reward=f"vlm[paper]:live@{fake.url}")]
    assert _same(judged[:EPISODES], mp4s) and _same(judged[EPISODES:], mp4s)


def test_a_rescore_gives_the_classifier_scores_of_the_live_judge(mw_run, tmp_path):
    # Judged from the mp4, a classifier's scores moved, and some verdicts flipped (5 of 140 on the demo).
    clf, copy, store = mw_run["classifier"], tmp_path / "same.safetensors", tmp_path / "s.db"
    shutil.copyfile(clf, copy)  # the same classifier under another reward identity
    argv = _evaluate(store, f"classifier:{clf}")
    argv[argv.index("--max-steps") + 1] = "24"
    assert main(argv) == 0
    assert (
        main(["rescore", "--store", str(store), "--from-reward", f"classifier:{clf}", "--reward", f"classifier:{copy}"])
        == 0
    )
    with ResultStore(store) as s:
        live, again = ([(r.success, r.score) for r in s.results(reward=f"classifier:{p}")] for p in (clf, copy))
    assert len(live) == EPISODES and live == again
