"""A VLM judge over any OpenAI-compatible chat-completions server (after WorldGym, Sec. 3.3, App. B).

Frames of the video go to the model as JPEG data URLs together with the prompt; ``n`` sampled
replies are parsed and voted. Which frames, how encoded, the prompt, the parsing and the vote
are the judge protocol's (`wpe.reward.protocols`: wpe's own, the paper's, WorldGym's), chosen by
the reward spec and recorded with every verdict, together with the model name the server reports.
Anything that prevents a decision gives ``success=None``, never a success: replies that decide
nothing under wpe's rule (a tie, unparsable replies) are a verdict of their own, a server that
kept failing past ``attempts`` (or answered without choices) gives a verdict with an ``error``,
which an evaluation stores as a reward error and can judge again.

Credentials never leave the request: the API key (read from an environment variable) and any
in the URL (``https://user:secret@host/v1``, ``?api_key=...``) are scrubbed from the spec, from
every message, log line and error, and from the answers a server sends back before they are
returned or cached (a server may echo what it was sent).

The HTTP client is httpx rather than the ``openai`` package: the retry policy (which
statuses, Retry-After, attempt counts) and the request/token counters are ours to state
and test, and it talks to vLLM/SGLang/Ollama the same way.
"""

from __future__ import annotations

import base64
import logging
import os
import random
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields
from typing import Any
from urllib.parse import parse_qsl, urlsplit, urlunsplit

import httpx
import numpy as np

from wpe.reward.base import RewardError, RewardModel, Verdict, check_text, check_video
from wpe.reward.cache import VerdictCache, cache_key
from wpe.reward.protocols import PROMPT, WPE, check_protocol, make_protocol
from wpe.secrets import scrub_spec

log = logging.getLogger(__name__)


class _ScrubLog(logging.Filter):
    """httpx logs every request's URL, user-info and query included: scrub the line."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.msg, record.args = scrub_spec(record.getMessage()), None
        return True


if not any(isinstance(f, _ScrubLog) for f in logging.getLogger("httpx").filters):
    logging.getLogger("httpx").addFilter(_ScrubLog())

OPENAI_URL = "https://api.openai.com/v1"

_RETRY_STATUS = {408, 409, 429}  # plus every 5xx
_FATAL_STATUS = {401: "the API key was refused", 403: "access denied"}
_TOKENS = ("prompt_tokens", "completion_tokens", "total_tokens")
_COUNTERS = (
    "judgements",
    "cache_hits",
    "requests",
    "retries",
    "errors",
    "unknown",
    "answers",
    "unparsed_answers",
    *_TOKENS,
)


@dataclass
class VLMConfig:
    model: str = "gpt-4o"  # an alias that moves between snapshots: pin a dated one to reproduce
    base_url: str = OPENAI_URL
    # The key is read from this variable only, never from config. None: OPENAI_API_KEY, sent only
    # to OpenAI's own host, so a local server URL never receives the user's OpenAI key.
    api_key_env: str | None = None
    # The judge protocol (wpe.reward.protocols), set by the spec: "wpe" (vlm:...), "paper" or "worldgym"
    # (vlm[paper]:..., vlm[worldgym,threshold=X]:...). The fields from temperature to prompt are wpe's
    # own protocol's; the other two fix them.
    protocol: str = WPE
    threshold: float | None = None  # worldgym: the score that is a success (None: 1, full completion)
    # worldgym: task id -> partial-credit criterion, which makes that task's rubric 0 / 0.5 / 1 (a
    # criterion given to `judge` for one video, e.g. its start image's, takes its place)
    partial_criteria: dict[str, str] | None = None
    n: int = 5  # sampled answers per video, voted (the reference code's 5)
    use_n_param: bool = True  # False for servers that reject `n`: then one request per sample
    temperature: float | None = None  # None: the server's default (1.0 at OpenAI), so samples differ
    max_tokens: int | None = 512
    num_frames: int = 8  # evenly spaced, first and last included
    stride: int | None = None  # every stride-th frame (plus the last) instead of num_frames
    resize: int | None = 256  # longer image side in pixels; None sends frames at their own size
    jpeg_quality: int = 90
    image_detail: str | None = None  # OpenAI's "low"/"high"/"auto"; None leaves it out
    prompt: str = PROMPT  # must contain {task}
    timeout_s: float = 60.0
    attempts: int = 4  # tries per request, for 408/409/429/5xx, timeouts and connection errors
    backoff_s: float = 1.0  # first retry delay; doubles per attempt, with jitter
    max_backoff_s: float = 30.0
    max_retry_after_s: float = 120.0  # cap on a server's Retry-After
    concurrency: int = 4  # parallel requests in judge_many
    cache: str | None = None  # SQLite verdict cache path; None: no cache

    def __post_init__(self) -> None:
        checks = [
            (self.n >= 1, f"n must be >= 1, got {self.n}"),
            (self.num_frames >= 2, f"num_frames must be >= 2, got {self.num_frames}"),
            (self.stride is None or self.stride >= 1, f"stride must be >= 1, got {self.stride}"),
            (self.resize is None or self.resize >= 16, f"resize must be >= 16 px, got {self.resize}"),
            (1 <= self.jpeg_quality <= 95, f"jpeg_quality must be in [1, 95], got {self.jpeg_quality}"),
            (self.attempts >= 1, f"attempts must be >= 1, got {self.attempts}"),
            (self.timeout_s > 0 and self.concurrency >= 1, "timeout_s must be > 0 and concurrency >= 1"),
            (bool(self.model), "model name is empty"),
        ]
        for ok, msg in checks:
            if not ok:
                raise RewardError(f"VLM config: {msg}")
        try:
            self.prompt.format(task="x")
        except (KeyError, IndexError, ValueError) as e:
            raise RewardError(f"VLM config: prompt must contain {{task}} and no other fields: {e}") from e
        if "{task}" not in self.prompt:
            raise RewardError("VLM config: prompt must contain {task}")
        check_protocol(self, {f.name: f.default for f in fields(self)})


class _Unjudgeable(Exception):
    """This video got no answer (server errors past the retries): a verdict with an error."""


class VLMReward(RewardModel):
    def __init__(self, config: VLMConfig | None = None):
        self.config = c = config or VLMConfig()
        self.protocol = make_protocol(c)
        self.spec = scrub_spec(f"vlm{self.protocol.tag}:{c.model}@{c.base_url}")
        url = urlsplit(c.base_url)
        # The endpoint under the base URL's path; a query (?api-version=..., ?api_key=...) stays last.
        self._url = urlunsplit(url._replace(path=url.path.rstrip("/") + "/chat/completions"))
        is_openai = url.hostname == urlsplit(OPENAI_URL).hostname
        env = c.api_key_env or ("OPENAI_API_KEY" if is_openai else None)
        key = os.environ.get(env, "") if env else ""
        if not key and is_openai:
            raise RewardError(f"no API key for {scrub_spec(c.base_url)}: set the environment variable {env}")
        if key and url.scheme == "http" and url.hostname not in ("localhost", "127.0.0.1", "::1"):
            raise RewardError(f"refusing to send an API key over plain http to {url.hostname}; use https")
        # Kept only to scrub them from any text we log, record or cache.
        self._secrets = sorted({key, *_url_secrets(c.base_url)} - {""}, key=len, reverse=True)
        basic = url.username is not None  # httpx sends a URL's user-info as HTTP Basic auth
        if key and basic:  # one Authorization header: the URL's would silently replace the key's
            raise RewardError(
                f"{scrub_spec(c.base_url)}: credentials in the URL (sent as HTTP Basic auth) and an API key from "
                f"{env} (sent as a Bearer token) both go in the one Authorization header; give one of them"
            )
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        # What a 401 means: the credentials sent were refused (say which), or none were sent (then:
        # where to put a key).
        self._unauthorized = (
            f"the API key from {env} (a Bearer token) was refused"
            if key
            else "the credentials in the URL (HTTP Basic auth) were refused"
            if basic
            else "the server requires an API key and none was sent: "
            + (
                f"set the environment variable {env}"
                if env
                else "put it in an environment variable and name that with the api_key_env option "
                "(wpe evaluate --judge-api-key-env, wpe validate-reward --api-key-env)"
            )
        )
        self._warned_short = False  # a server that sends fewer choices than `n` asks: said once
        self._client = httpx.Client(headers=headers, timeout=httpx.Timeout(c.timeout_s))
        self._cache = VerdictCache(c.cache) if c.cache else None
        self._lock = threading.Lock()
        self._stats: dict[str, int] = dict.fromkeys(_COUNTERS, 0)
        self._server_models: set[str] = set()

    def close(self) -> None:
        self._client.close()
        if self._cache is not None:
            self._cache.close()

    def stats(self) -> dict[str, Any]:
        with self._lock:
            models = sorted(self._server_models)
            return {"model": self.config.model, **self.protocol.record(), "server_models": models, **self._stats}

    def _count(self, **inc: int) -> None:
        with self._lock:
            for k, v in inc.items():
                self._stats[k] += v

    def judge_many(
        self, videos: Sequence[np.ndarray], instructions: Sequence[str], tasks: Sequence[str] | None = None
    ) -> list[Verdict]:
        tasks = tasks if tasks is not None else [""] * len(videos)
        if not len(videos) == len(instructions) == len(tasks):
            raise RewardError(f"judge_many: {len(videos)} videos but {len(instructions)} instructions/tasks")
        with ThreadPoolExecutor(max_workers=self.config.concurrency) as pool:
            return list(pool.map(self.judge, videos, instructions, tasks))

    def judge(
        self, frames: np.ndarray, instruction: str, task: str = "", partial_criterion: str | None = None
    ) -> Verdict:
        c, p = self.config, self.protocol
        frames = check_video(frames)
        # The video's own criterion (its start image's) over its task's; only worldgym's rubric reads one.
        criterion = (partial_criterion or (c.partial_criteria or {}).get(task)) if p.partial else None
        prompt = p.prompt(check_text(instruction), criterion)
        idx = p.select(frames)
        jpegs = [p.encode(frames[i]) for i in idx]
        sampling = f"{p.temperature}|{p.max_tokens}|{p.image_detail}"
        # wpe's keys are those of the versions before protocols, so existing caches still hit. The
        # criterion is in the prompt, so in the key; without one the prompt, and the key, are as before.
        key = cache_key("wpe-vlm-v1" + p.tag, c.base_url, c.model, str(c.n), sampling, prompt, *jpegs)
        self._count(judgements=1)
        if self._cache is not None and (hit := self._cache.get(key)) is not None:
            self._count(cache_hits=1, unknown=int(hit["success"] is None))
            return Verdict(hit["success"], hit["score"], {**hit["detail"], "cached": True, "requests": 0})
        head = {**p.record(), "model": c.model, "n": c.n, "frames": idx}
        if criterion:  # the rubric judged under (worldgym's 0 / 0.5 / 1); a verdict without one reads as before
            head["partial_criterion"] = criterion
        try:
            if not idx:  # the authors' rule stops at an all-black frame: here the first one
                raise _Unjudgeable("no frame to send: the first frame is all black")
            answers, usage, requests, server_model = self._sample(prompt, jpegs)
        except _Unjudgeable as e:
            self._count(errors=1, unknown=1)
            return Verdict(None, None, {**head, "error": str(e), "cached": False}, error=str(e))
        votes = [p.parse(a, criterion) for a in answers]
        answers = [self._scrub(a) for a in answers]  # a server may echo the key or URL it was sent
        d = p.decide(votes, c.n)
        detail = {**head, "server_model": server_model, "votes": d.votes, "answers": answers, "usage": usage}
        unparsed = votes.count(None)
        self._count(unknown=int(d.success is None), answers=len(votes), unparsed_answers=unparsed, **usage)
        if self._cache is not None:
            self._cache.put(key, c.model, c.n, {"success": d.success, "score": d.score, "detail": detail})
        return Verdict(d.success, d.score, {**detail, "cached": False, "requests": requests})

    def _sample(self, prompt: str, jpegs: list[bytes]) -> tuple[list[str], dict[str, int], int, str | None]:
        """Collect n answers: by `n`, topped up by further requests where a server returns fewer.
        Also returns the model name(s) the server reports (an alias resolves to a dated snapshot)."""
        c, p = self.config, self.protocol
        image = {"detail": p.image_detail} if p.image_detail else {}
        content: list[dict[str, Any]] = [{"type": "text", "text": prompt}] + [
            {
                "type": "image_url",
                "image_url": {"url": "data:image/jpeg;base64," + base64.b64encode(j).decode(), **image},
            }
            for j in jpegs
        ]
        body: dict[str, Any] = {"model": c.model, "messages": [{"role": "user", "content": content}]}
        if p.temperature is not None:
            body["temperature"] = p.temperature
        if p.max_tokens is not None:
            body["max_tokens"] = p.max_tokens
        answers: list[str] = []
        usage = dict.fromkeys(_TOKENS, 0)
        requests = 0
        reported: list[str] = []
        while len(answers) < c.n and requests < c.n:  # each round adds >= 1 answer, so this ends
            want = c.n - len(answers)
            if c.use_n_param and want > 1:
                body["n"] = want
            else:
                body.pop("n", None)
            data, tries = self._post(body)
            requests += tries
            choices = data.get("choices") if isinstance(data, dict) else None
            if not isinstance(choices, list) or not choices:
                raise _Unjudgeable(self._scrub(f"{self._url}: response has no choices: {str(data)[:200]}"))
            if "n" in body and len(choices) < want:
                self._warn_short(len(choices), want)
            for ch in choices[:want]:
                msg = ch.get("message") if isinstance(ch, dict) else None
                text = msg.get("content") if isinstance(msg, dict) else None
                answers.append(text if isinstance(text, str) else "")
            for k, v in (data.get("usage") or {}).items():
                if k in usage and isinstance(v, int):
                    usage[k] += v
            name = data.get("model")
            if isinstance(name, str) and name and (name := self._scrub(name[:200])) not in reported:
                reported.append(name)
        with self._lock:
            self._server_models.update(reported)
        return answers, usage, requests, ", ".join(reported) or None

    def _warn_short(self, got: int, asked: int) -> None:
        with self._lock:
            if self._warned_short:
                return
            self._warned_short = True
        log.warning(
            "%s: the server returned %d choice(s) where n=%d asked for more (it ignores n, as Ollama does); "
            "topping up with further requests, so each verdict still votes over n replies (the authors' scripts "
            "would vote over the %d it sent; docs/judge.md)",
            self._scrub(self._url),
            got,
            asked,
            got,
        )

    def _post(self, body: dict[str, Any]) -> tuple[Any, int]:
        """POST with retries; returns (parsed JSON, attempts made). Config errors raise RewardError."""
        c = self.config
        error = ""
        for attempt in range(1, c.attempts + 1):
            self._count(requests=1)
            retry_after: float | None = None
            try:
                r = self._client.post(self._url, json=body)
            except httpx.TimeoutException:
                error = f"no response within {c.timeout_s:g} s"
            except httpx.TransportError as e:
                error = f"cannot reach the server: {type(e).__name__}: {e}"
            else:
                if r.status_code == 200:
                    try:
                        return r.json(), attempt
                    except ValueError:
                        error = f"HTTP 200 with a body that is not JSON: {r.text[:200]!r}"
                else:
                    error = f"HTTP {r.status_code}: {_error_message(r)}"
                    if r.status_code in _FATAL_STATUS:
                        why = self._unauthorized if r.status_code == 401 else _FATAL_STATUS[r.status_code]
                        raise RewardError(self._scrub(f"{self._url}: {why} ({error})"))
                    if r.status_code == 404:
                        raise RewardError(
                            self._scrub(f"{self._url}: model '{c.model}' not found, or wrong base URL ({error})")
                        )
                    if r.status_code not in _RETRY_STATUS and r.status_code < 500:
                        raise _Unjudgeable(self._scrub(f"{self._url}: {error}"))
                    retry_after = _retry_after(r)
            if attempt < c.attempts:
                delay = self._delay(attempt, retry_after)
                where, why = self._scrub(self._url), self._scrub(error)
                log.warning("%s: %s; retry %d/%d in %.2f s", where, why, attempt, c.attempts - 1, delay)
                self._count(retries=1)
                time.sleep(delay)
        raise _Unjudgeable(self._scrub(f"{self._url}: gave up after {c.attempts} attempt(s): {error}"))

    def _delay(self, attempt: int, retry_after: float | None) -> float:
        c = self.config
        if retry_after is not None:
            return min(max(retry_after, 0.0), c.max_retry_after_s)
        return min(c.max_backoff_s, c.backoff_s * 2 ** (attempt - 1)) * random.uniform(0.5, 1.0)

    def _scrub(self, text: str) -> str:
        """``text`` without the API key, URL credentials or anything shaped like a token."""
        for secret in self._secrets:
            text = text.replace(secret, "***")
        return scrub_spec(text)


def _url_secrets(base_url: str) -> list[str]:
    """The credentials a base URL carries: its password (and the Basic-auth token httpx makes of
    it) and the values of its query's key/token/secret options."""
    try:
        url, query = httpx.URL(base_url), parse_qsl(urlsplit(base_url).query)
    except (httpx.InvalidURL, ValueError):  # the request says what is wrong with it
        return []
    out = [url.password, base64.b64encode(f"{url.username}:{url.password}".encode()).decode()] if url.password else []
    return out + [v for k, v in query if v and scrub_spec(f"{k}={v}") != f"{k}={v}"]


def _retry_after(r: httpx.Response) -> float | None:
    """Seconds to wait from `retry-after-ms` (OpenAI) or `Retry-After` (seconds; dates are ignored)."""
    for name, scale in (("retry-after-ms", 1e-3), ("retry-after", 1.0)):
        v = r.headers.get(name)
        if v is not None:
            try:
                return float(v) * scale
            except ValueError:
                continue
    return None


def _error_message(r: httpx.Response) -> str:
    try:
        err = r.json().get("error")
        msg = err.get("message") if isinstance(err, dict) else err
        if msg:
            return str(msg)[:300]
    except (ValueError, AttributeError):
        pass
    return r.text[:300] or r.reason_phrase
