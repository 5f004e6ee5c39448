"""The spec-string factory: ``make_reward`` builds the reward model a spec names.

The VLM judge and the classifier are imported only when a spec uses them (the classifier loads
torch); both depend on ``wpe.reward.base``, never on this module.

Specs name a reward model on the command line:

    vlm                          GPT-4o at the OpenAI API
    vlm:MODEL                    another model at the OpenAI API
    vlm:MODEL@http://host:port/v1  any OpenAI-compatible server (vLLM, SGLang, Ollama)
    classifier:PATH              a checkpoint written by `wpe train-reward`
    oracle                       the episode's own success label (a validation baseline)

A URL may carry credentials (``https://user:secret@host/v1``, ``...?api_key=...``); wherever a
spec is stored or printed it is scrubbed of them (`wpe.secrets.scrub_spec`). The spec names
what judges; how the judge is reached is not part of it: the VLM client's settings (``attempts``,
``timeout_s``, ``api_key_env``, ``cache``, ...) are ``options``, which the commands set from flags
(``wpe evaluate``/``rescore --judge-attempts/--judge-timeout/--judge-api-key-env/--judge-cache``,
``wpe validate-reward --attempts/--timeout/...``), so changing a time-out resumes the same run.
"""

from __future__ import annotations

from typing import Any

from wpe.reward.base import OracleReward, RewardError, RewardModel


def make_reward(spec: str, **options: Any) -> RewardModel:
    """Build a reward model from a spec (see the module doc); ``options`` go to the VLM config."""
    kind, _, arg = spec.strip().partition(":")
    if kind == "oracle" and not arg:
        _no_options(spec, options)
        return OracleReward()
    if kind == "classifier":
        if not arg:
            raise RewardError(f"reward spec '{spec}': expected classifier:PATH")
        _no_options(spec, options)
        from wpe.reward.classifier import ClassifierReward

        return ClassifierReward.load(arg)
    if kind == "vlm":
        from wpe.reward.vlm import VLMConfig, VLMReward

        model, base_url = _split_model_url(arg)
        cfg: dict[str, Any] = {"model": model} if model else {}
        if base_url:
            cfg["base_url"] = base_url
        try:
            config = VLMConfig(**cfg, **options)
        except TypeError as e:
            raise RewardError(f"reward spec '{spec}': {e}") from e
        return VLMReward(config)
    raise RewardError(f"unknown reward spec '{spec}': expected vlm[:MODEL[@URL]], classifier:PATH or oracle")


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
