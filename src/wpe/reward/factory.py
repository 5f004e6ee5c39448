"""The spec-string factory: ``make_reward`` builds the reward model a spec names.

The VLM judge and the classifier are imported only when a spec uses them (the classifier loads
torch); both depend on ``wpe.reward.base``, never on this module.

Specs name a reward model on the command line:

    vlm                          GPT-4o at the OpenAI API
    vlm:MODEL                    another model at the OpenAI API
    vlm:MODEL@http://host:port/v1  any OpenAI-compatible server (vLLM, SGLang, Ollama)
    vlm[paper]:MODEL@URL         the same judge under the paper authors' protocol
    vlm[worldgym]:MODEL@URL      ... under WorldGym's 0 / 0.5 / 1 rubric (success: a score of 1);
    vlm[worldgym,threshold=0.5]:MODEL@URL   ... where a score of 0.5 is a success too
    classifier:PATH              a checkpoint written by `wpe train-reward`
    oracle                       the episode's own success label (a validation baseline)

The judge protocol (`wpe.reward.protocols`, docs/judge.md) shapes verdicts, so it is part of the
spec and of a store's reward identity; no bracket is wpe's own protocol, as before protocols.

A URL may carry credentials (``https://user:secret@host/v1``, ``...?api_key=...``); wherever a
spec is stored or printed it is scrubbed of them (`wpe.secrets.scrub_spec`). The spec names
what judges; how the judge is reached is not part of it: the VLM client's settings (``attempts``,
``timeout_s``, ``api_key_env``, ``cache``, ...) are ``options``, which the commands set from flags
(``wpe evaluate``/``rescore --judge-attempts/--judge-timeout/--judge-api-key-env/--judge-cache``,
``wpe validate-reward --attempts/--timeout/...``), so changing a time-out resumes the same run.
"""

from __future__ import annotations

import re
from typing import Any

from wpe.reward.base import OracleReward, RewardError, RewardModel
from wpe.reward.protocols import WPE, parse_protocol

_VLM = re.compile(r"vlm(?:\[([^\]]*)\])?")


def make_reward(spec: str, device: str = "auto", **options: Any) -> RewardModel:
    """Build a reward model from a spec (see the module doc); a classifier loads on ``device``
    (`wpe.torch_utils.resolve_device`), ``options`` go to the VLM config."""
    kind, _, arg = spec.strip().partition(":")
    if kind == "oracle" and not arg:
        _no_options(spec, options)
        return OracleReward()
    if kind == "classifier":
        if not arg:
            raise RewardError(f"reward spec '{spec}': expected classifier:PATH")
        _no_options(spec, options)
        from wpe.reward.classifier import ClassifierReward

        return ClassifierReward.load(arg, device)
    if protocol := vlm_protocol(spec):
        from wpe.reward.vlm import VLMConfig, VLMReward

        if chosen := {"protocol", "threshold"} & set(options):
            raise RewardError(f"reward spec '{spec}': {sorted(chosen)} are set by the spec (vlm[PROTOCOL]:...)")
        model, base_url = _split_model_url(arg)
        cfg: dict[str, Any] = {"model": model} if model else {}
        if base_url:
            cfg["base_url"] = base_url
        cfg["protocol"], cfg["threshold"] = protocol
        try:
            config = VLMConfig(**cfg, **options)
        except TypeError as e:
            raise RewardError(f"reward spec '{spec}': {e}") from e
        return VLMReward(config)
    raise RewardError(
        f"unknown reward spec '{spec}': expected vlm[:MODEL[@URL]], vlm[PROTOCOL]:MODEL@URL, classifier:PATH or oracle"
    )


def vlm_protocol(spec: str) -> tuple[str, float | None] | None:
    """(protocol, threshold) of a VLM spec; None for other specs."""
    kind = spec.strip().partition(":")[0]
    m = _VLM.fullmatch(kind)
    if m is None:
        return None
    return (WPE, None) if m.group(1) is None else parse_protocol(m.group(1), spec)


def _split_model_url(arg: str) -> tuple[str, str]:
    # Model names may hold ':' (Ollama's llava:13b), so the URL is found by its scheme.
    for scheme in ("@http://", "@https://"):
        i = arg.find(scheme)
        if i >= 0:
            return arg[:i], arg[i + 1 :]
    return arg, ""


def _no_options(spec: str, options: dict[str, Any]) -> None:
    if options:
        raise RewardError(f"reward spec '{spec}' takes no options, got {sorted(options)}")
