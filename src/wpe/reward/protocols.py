"""Judge protocols: which frames a VLM judge sends, how they are encoded, what it asks, and how
the sampled replies become a verdict. docs/judge.md says what each protocol is and why.

``wpe``       wpe's own (the default, ``vlm:MODEL@URL``): evenly spaced frames including the last,
              resized, a reworded prompt, the last 'Answer: Yes/No' of a reply, a tie decides nothing.
``paper``     the authors' judge (``vlm[paper]:...``; world-model-eval/world-model-eval
              ``vlm_reward.py``): every 20th frame from the first up to the first all-black one,
              JPEG quality 95 at native size, their prompt, 'Answer: Yes' anywhere, case-sensitive;
              Yes when at least ceil(n/2) of the n replies say so.
``worldgym``  the WorldGym harness (``vlm[worldgym]:...``, ``vlm[worldgym,threshold=0.5]:...``;
              world-gymnast/world-model-eval ``src/world_model_eval/utils.py``): every 3rd frame,
              a 0 / 0.5 / 1 rubric, the first 'Final Score: X' of a reply, the most voted score
              (ties to the higher, no parsed reply: 0), a success when it reaches ``threshold``.

The prompt texts of ``paper`` and ``worldgym`` are quoted verbatim from those files (facts of the
protocols, typo and missing space included); the code is ours.
"""

from __future__ import annotations

import io
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import partial
from typing import Any
from typing import Protocol as Structural

import numpy as np
from PIL import Image

from wpe.reward.base import RewardError

WPE, PAPER, WORLDGYM = "wpe", "paper", "worldgym"
PROTOCOLS = (WPE, PAPER, WORLDGYM)

# --- wpe's own -------------------------------------------------------------------------------

# The content of the paper's judge prompt (App. B and the world-model-eval code): frames of
# a policy rollout; did the robot do the task; reason, then answer Yes/No; and, because
# GPT-4o otherwise gives many false negatives on low-resolution video, do not be strict
# about object identity.
PROMPT = (
    "The following images are frames, in order, from the video of a robot policy rollout. "
    "Help me decide whether the policy succeeded: does the robot successfully complete the task below?\n"
    "Task: {task}\n"
    "(The task text may be slightly truncated.)\n"
    "Explain your reasoning first, then end with a final line that is exactly 'Answer: Yes' or 'Answer: No'.\n"
    "Note: the video is low resolution, so the particular objects named in the task can be hard to make out. "
    "If the robot completed the task apart from the exact identity of the objects involved, give it the "
    "benefit of the doubt."
)

_ANSWER = re.compile(r"answer\s*[:：]\s*\**\s*(yes|no)\b", re.IGNORECASE)

# --- the authors' (quoted) -------------------------------------------------------------------

# vlm_reward.py: the stripped first block, then the low-resolution note appended with no
# separator (its own block is stripped too), so "...truncated a bit.Note: Since...".
PAPER_PROMPT = (
    "Here is a sequence of frames from a policy rollout video. I need your help determining whether the "
    "policy is successful. Does the robot successfully complete the following task? Explain your reasoning, "
    "and then output 'Answer: Yes' or 'Answer: No'.\n"
    "Task: {task}\n"
    "\n"
    "Note: The Task may have been truncated a bit."
    "Note: Since the video is low resolution, it may be hard to identify specific object identities in from "
    "Task description in the video. If the robot completed the task successfully, up to the identity of the "
    "objects involved, give the robot the benefit of the doubt."
)
PAPER_STRIDE = 20  # vlm_reward.py encode_video(stride=20)
WORLDGYM_STRIDE = 3  # utils.py encode_video(stride=3) since commit da8ae79 (20 at the code release)
AUTHORS_JPEG_QUALITY = 95  # cv2.imencode(".jpg", frame) without parameters: OpenCV's default, 95

# utils.py predict(): the rubric without and with a trial's partial-credit criterion.
WORLDGYM_RUBRIC = (
    'Score rubric:\n0 = Failure: instruction "{instruction}" not completed.\n1 = Success: instruction completed.'
)
WORLDGYM_PARTIAL_RUBRIC = (
    "Score rubric (choose exactly ONE number):\n"
    '0   = Failure: little or no progress toward: "{instruction}"\n'
    '0.5 = Partial: "{partial}" achieved BUT the instruction not fully completed\n'
    "1   = Success: Instruction fully completed (counts even if partial also true)"
)
WORLDGYM_PROMPT = (
    "Here is a sequence of frames from a robot policy which has been rolled out in a "
    "video-generation-based world model.\n"
    "I need your help determining whether the policy is successful. How successfully does the robot "
    "complete the following task?\n"
    "\n"
    "Instruction: {instruction}\n"
    "{rubric}\n"
    "\n"
    "Provide brief reasoning (2-3 sentences). Then output EXACTLY one final line:\n"
    "Final Score: X\n"
    "Where X is {values}.\n"
    "No extra numbers after that line.\n"
    "Note: Since this video was generated by a video prediction model (conditioned on robot actions), it may "
    "contain some artifacts due to the video model capacity."
)
# Their patterns, searched (first match), case-insensitive. Unanchored, as theirs: without a
# partial criterion "Final Score: 0.5" reads as 0.
_SCORE = re.compile(r"Final\s*Score:\s*(0(?:\.0)?|1(?:\.0)?)", re.IGNORECASE)
_PARTIAL_SCORE = re.compile(r"Final\s*Score:\s*(0\.5|0(?:\.0)?|1(?:\.0)?)", re.IGNORECASE)

Vote = bool | float | None  # a reply's answer (Yes/No, or a score); None: it names none


@dataclass(frozen=True)
class Decision:
    success: bool | None
    score: float | None
    votes: dict[str, int]


@dataclass(frozen=True)
class Protocol:
    """One protocol's rules, as small functions the judge calls in turn."""

    name: str
    tag: str  # the spec's bracket ("" for wpe, "[paper]", "[worldgym,threshold=0.5]"): part of the identity
    select: Callable[[np.ndarray], list[int]]  # video -> indices of the frames sent
    encode: Callable[[np.ndarray], bytes]  # frame -> JPEG
    prompt: Callable[[str, str | None], str]  # (instruction, partial-credit criterion) -> prompt text
    parse: Callable[[str | None, str | None], Vote]  # (reply, partial-credit criterion) -> vote
    decide: Callable[[list[Vote], int], Decision]  # (votes, n asked for) -> verdict
    max_tokens: int | None  # request fields; None leaves them out
    temperature: float | None
    image_detail: str | None
    threshold: float | None = None  # worldgym: the score that counts as a success
    partial: bool = False  # worldgym: a video's partial-credit criterion makes its rubric 0 / 0.5 / 1

    def record(self) -> dict[str, Any]:
        """What every verdict records of its protocol."""
        return {"protocol": self.name, **({} if self.threshold is None else {"threshold": self.threshold})}


# --- frames and encoding -----------------------------------------------------------------------


def frame_indices(t: int, num_frames: int, stride: int | None = None) -> list[int]:
    """wpe: frames spread over the whole video, always ending on the last frame."""
    if stride:
        idx = list(range(0, t, stride))
        return idx if idx[-1] == t - 1 else [*idx, t - 1]
    return sorted({int(i) for i in np.linspace(0, t - 1, min(num_frames, t)).round()})


def every_stride_until_black(frames: np.ndarray, stride: int) -> list[int]:
    """The authors' rule: frames 0, stride, 2*stride, ..., stopping at the first of those that is
    all black (every value 0). The last frame is sent only when it falls on the stride."""
    idx: list[int] = []
    for i in range(0, len(frames), stride):
        if not frames[i].any():
            break
        idx.append(i)
    return idx


def encode_jpeg(frame: np.ndarray, resize: int | None, quality: int) -> bytes:
    """JPEG (4:2:0, libjpeg's standard tables scaled to ``quality``, as OpenCV's default encoder
    writes), the longer side resized bicubically to ``resize`` unless None."""
    img = Image.fromarray(frame)
    if resize is not None and max(img.size) != resize:
        scale = resize / max(img.size)
        img = img.resize(
            (max(1, round(img.width * scale)), max(1, round(img.height * scale))), Image.Resampling.BICUBIC
        )
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


# --- replies and votes ------------------------------------------------------------------------


def parse_answer(text: str | None) -> bool | None:
    """wpe: the last 'Answer: Yes/No' in a reply (the final answer follows the reasoning), any
    case, markdown allowed; None if absent."""
    matches = _ANSWER.findall(text or "")
    return None if not matches else matches[-1].lower() == "yes"


def parse_paper(text: str | None) -> bool | None:
    """paper: 'Answer: Yes' anywhere, exact case, is Yes (so a reply quoting both options is Yes);
    else 'Answer: No' is No, and None marks a reply with neither (the vote counts it as No)."""
    text = text or ""
    return True if "Answer: Yes" in text else False if "Answer: No" in text else None


def parse_score(text: str | None, with_partial: bool) -> float | None:
    """worldgym: the first 'Final Score: X' (0, 1, and 0.5 where the rubric offers it) as a float."""
    m = (_PARTIAL_SCORE if with_partial else _SCORE).search(text or "")
    return None if m is None else float(m.group(1))


def _yes_no(votes: list[Vote]) -> dict[str, int]:
    yes, no = sum(v is True for v in votes), sum(v is False for v in votes)
    return {"yes": yes, "no": no, "unparsed": len(votes) - yes - no}


def decide_majority(votes: list[Vote], n: int) -> Decision:
    """wpe: Yes when more parsed replies say Yes than No; a tie (or nothing parsed) decides nothing."""
    counts = _yes_no(votes)
    yes, no = counts["yes"], counts["no"]
    success = True if yes > no else False if no > yes else None
    return Decision(success, yes / (yes + no) if yes + no else None, counts)


def decide_paper(votes: list[Vote], n: int) -> Decision:
    """paper: Yes when at least ceil(n/2) of the n replies asked for say Yes; anything else is No
    (unparsed replies, and replies a server never sent), so there is always a verdict."""
    counts = _yes_no(votes)
    return Decision(counts["yes"] >= math.ceil(n / 2), counts["yes"] / n, counts)


def decide_score(votes: list[Vote], n: int, threshold: float) -> Decision:
    """worldgym: the most voted score, ties to the higher; 0 when no reply parsed. A success when
    the score reaches ``threshold``."""
    counts = {s: sum(v == s for v in votes if v is not None) for s in (0.0, 0.5, 1.0)}
    score = max(counts, key=lambda s: (counts[s], s)) if any(counts.values()) else 0.0
    tally = {f"{s:g}": c for s, c in counts.items()} | {"unparsed": sum(v is None for v in votes)}
    return Decision(score >= threshold, score, tally)


# --- choosing a protocol ----------------------------------------------------------------------


class JudgeSettings(Structural):
    """The judge settings a protocol reads (`wpe.reward.vlm.VLMConfig` holds them); named here by
    shape so that the protocols need nothing from the client that uses them."""

    protocol: str
    threshold: float | None
    partial_criteria: dict[str, str] | None
    num_frames: int
    stride: int | None
    resize: int | None
    jpeg_quality: int
    prompt: str
    max_tokens: int | None
    temperature: float | None
    image_detail: str | None


# The VLMConfig fields that only wpe's protocol reads; the others fix them.
WPE_FIELDS = ("num_frames", "stride", "resize", "jpeg_quality", "prompt", "max_tokens", "temperature", "image_detail")


def parse_protocol(text: str, spec: str) -> tuple[str, float | None]:
    """The bracket of a spec ``vlm[NAME(,threshold=X)]:...`` as (protocol, threshold)."""
    name, *opts = (part.strip() for part in text.split(","))
    if name == WPE:
        raise RewardError(
            f"reward spec '{spec}': wpe's own protocol is the default; write it without brackets "
            "(vlm:MODEL@URL), so a store keeps one identity for it"
        )
    if name not in PROTOCOLS:
        raise RewardError(f"reward spec '{spec}': unknown judge protocol '{name}'; expected paper or worldgym")
    threshold = None
    for opt in opts:
        key, eq, value = opt.partition("=")
        if name != WORLDGYM or key.strip() != "threshold" or not eq:
            raise RewardError(
                f"reward spec '{spec}': unknown protocol option '{opt}'; only vlm[worldgym,threshold=X] takes one"
            )
        try:
            threshold = float(value)
        except ValueError:
            raise RewardError(f"reward spec '{spec}': threshold must be a number, got '{value}'") from None
    return name, threshold


def check_protocol(c: JudgeSettings, defaults: Mapping[str, Any]) -> None:
    """Protocol settings that do not fit the chosen protocol are errors, never silently unused."""
    if c.protocol not in PROTOCOLS:
        raise RewardError(f"VLM config: protocol must be one of {', '.join(PROTOCOLS)}, got '{c.protocol}'")
    if c.protocol != WPE:
        for name in WPE_FIELDS:
            if getattr(c, name) != defaults[name]:
                raise RewardError(
                    f"VLM config: protocol '{c.protocol}' fixes {name} (as the authors' code does); "
                    f"got {name}={getattr(c, name)!r}, which only wpe's own protocol (vlm:...) takes"
                )
    if c.protocol != WORLDGYM and (c.threshold is not None or c.partial_criteria):
        raise RewardError(
            f"VLM config: threshold and partial_criteria belong to the worldgym protocol, not '{c.protocol}'"
        )
    if c.threshold is not None and not 0 < c.threshold <= 1:
        raise RewardError(f"VLM config: threshold must be in (0, 1] (a score of 0, 0.5 or 1), got {c.threshold}")
    for task, text in (c.partial_criteria or {}).items():
        if not isinstance(text, str) or not text.strip():
            raise RewardError(f"VLM config: partial_criteria['{task}'] must be a non-empty text, got {text!r}")


def make_protocol(c: JudgeSettings) -> Protocol:
    """The rules of ``c.protocol``; wpe's read the config's frame, image and prompt settings."""
    if c.protocol == WPE:
        return Protocol(
            WPE,
            "",
            select=lambda frames: frame_indices(len(frames), c.num_frames, c.stride),
            encode=partial(encode_jpeg, resize=c.resize, quality=c.jpeg_quality),
            prompt=lambda instruction, criterion: c.prompt.format(task=instruction.strip()),
            parse=lambda reply, criterion: parse_answer(reply),
            decide=decide_majority,
            max_tokens=c.max_tokens,
            temperature=c.temperature,
            image_detail=c.image_detail,
        )
    native = partial(encode_jpeg, resize=None, quality=AUTHORS_JPEG_QUALITY)  # the server resizes
    if c.protocol == PAPER:
        return Protocol(
            PAPER,
            "[paper]",
            select=partial(every_stride_until_black, stride=PAPER_STRIDE),
            encode=native,
            prompt=lambda instruction, criterion: PAPER_PROMPT.format(task=instruction),
            parse=lambda reply, criterion: parse_paper(reply),
            decide=decide_paper,
            max_tokens=None,
            temperature=None,
            image_detail=None,
        )
    threshold = 1.0 if c.threshold is None else c.threshold
    return Protocol(
        WORLDGYM,
        "[worldgym]" if threshold == 1.0 else f"[worldgym,threshold={threshold:g}]",
        select=partial(every_stride_until_black, stride=WORLDGYM_STRIDE),
        encode=native,
        prompt=worldgym_prompt,
        parse=lambda reply, criterion: parse_score(reply, criterion is not None),
        decide=partial(decide_score, threshold=threshold),
        max_tokens=None,
        temperature=None,
        image_detail=None,
        threshold=threshold,
        partial=True,
    )


def worldgym_prompt(instruction: str, partial_criterion: str | None) -> str:
    """WorldGym's prompt: the binary rubric, or the 0 / 0.5 / 1 one where there is a criterion."""
    if partial_criterion is None:
        rubric, values = WORLDGYM_RUBRIC.format(instruction=instruction), "0 or 1"
    else:
        rubric = WORLDGYM_PARTIAL_RUBRIC.format(instruction=instruction, partial=partial_criterion)
        values = "one of 0, 0.5, or 1"
    return WORLDGYM_PROMPT.format(instruction=instruction, rubric=rubric, values=values)
