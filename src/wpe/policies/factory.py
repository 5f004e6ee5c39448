"""The spec-string factory: ``make_policy`` builds the policy a spec names.

Each scheme lives in its own module, imported only when a spec uses it (remote clients and
torch load slowly); those modules depend on ``wpe.policies.base`` alone, never on this one.

Spec grammar (``make_policy``)::

    spec     := wrapper ":" spec | base
    wrapper  := "noise(" SIGMA ["," opt]* ")"        Gaussian action noise, clipped
              | "chunk(" K ["," opt]* ")"            re-plan every K steps
              | "bridge(" [opt ("," opt)*] ")"       7-dim Bridge actions -> WorldGym's 10-dim ones
    base     := "openpi:" WS_URL ["?" query]         openpi websocket policy server
              | "http:" HTTP_URL ["?" query]         OpenVLA-style JSON /act server
              | "replay:" [opt ("," opt)*]           recorded actions from ctx["actions"]
              | "sweep:" opt ("," opt)*              one action dimension at a time
              | "random:" [opt ("," opt)*]           uniform actions
              | "bc:" PATH ["?" query]               image behaviour-cloning checkpoint (wpe train-policy)
              | "suite:" NAME ["?root=" DIR]         a policy of a benchmark suite by name (wpe.policies.suite)
              | ["py:"] MODULE.PATH ":" FACTORY ["?" query]   factory(**query)
    opt      := KEY "=" VALUE
    query    := KEY "=" VALUE ("&" KEY "=" VALUE)*

The options of each are the fields of its config dataclass: ``NoiseConfig``, ``ChunkConfig``
and ``BridgeConfig`` (``wpe.policies.wrappers``; ``bridge()`` maps as WorldGym's
``rescale_bridge_action`` does, its inner policy is built for ``action_dim=7``, and a
``noise(...)`` goes inside it, where it cannot touch the gripper or the padding),
``OpenPIConfig`` and ``HttpConfig`` (``wpe.policies.remote``; ``openpi:``'s
``preset=libero|droid|aloha`` sets the options that send the observation of openpi's example
server of that name, and options beside it override them), ``ReplayConfig``, ``SweepConfig``
and ``RandomConfig`` (``wpe.policies.openloop``) and ``BCPolicyConfig`` (``wpe.policies.bc``);
an unknown option is refused with the valid list. Values are parsed as int, float,
``true``/``false``/``none``, else kept as strings. The scheme names above are reserved; ``py:``
forces an import path whose module has one of those names. Options in a URL's ``?query``
configure the client and are not sent to the server. Examples::

    noise(0.3,seed=1):chunk(4):openpi:ws://localhost:8000?resize=224x224&timeout=5
    bridge():http:http://gpu-box:8000/act?unnorm_key=bridge_orig    (OpenVLA in WorldGym's world model)
    bridge():noise(0.005):http:http://gpu-box:8000/act?unnorm_key=bridge_orig    (noise in Bridge units)
    openpi:ws://gpu-box:8000?preset=droid&fill=copy         (presets: libero, droid, aloha)
    openpi:ws://gpu-box:8000?preset=libero&action_dims=0,1,2,6    (7 LIBERO values -> Meta-World's 4)
    http:http://gpu-box:8000/act?unnorm_key=bridge_orig
    sweep:dim=2,amp=0.5,period=20
    bc:runs/bc/step-000300.safetensors?device=cpu
    mypkg.policies:make_policy?checkpoint=runs/a&temperature=0.0
"""

from __future__ import annotations

import re
from typing import Any

from wpe.policies.base import (
    BAD_SPEC,
    Policy,
    PolicyError,
    client_only_options,
    drop_url_options,
    parse_options,
    split_url,
)

_WRAPPERS = ("noise", "chunk", "bridge")
_WRAPPER = re.compile(rf"^({'|'.join(_WRAPPERS)})\(([^()]*)\):(.+)$", re.S)
_IMPORT = re.compile(r"^([A-Za-z_][\w.]*):([A-Za-z_]\w*)(?:\?(.*))?$", re.S)
_SCHEMES = ("openpi", "http", "replay", "sweep", "random", "bc", "suite", "py")


def policy_identity(spec: str) -> str:
    """The policy ``spec`` names, as the results store keys it: ``spec`` without its client-only
    options (``?timeout=``, ``connect_timeout``, ``api_key_env``: fields marked ``CLIENT_ONLY``
    in the scheme's config), at any depth of wrappers; every other option keeps its text and place.

    Two specs with one identity are one policy, so an evaluation started with ``?timeout=5``
    resumes with ``?timeout=30``. Specs that are not valid are returned as they are (stripped):
    ``make_policy`` names what is wrong with them.
    """
    spec = spec.strip()
    if m := _WRAPPER.match(spec):
        kind, args, inner = m.groups()
        return f"{kind}({args}):{policy_identity(inner)}"
    scheme, colon, rest = spec.partition(":")
    if colon and scheme in ("openpi", "http"):
        from wpe.policies import remote

        config = remote.OpenPIConfig if scheme == "openpi" else remote.HttpConfig
        return f"{scheme}:{drop_url_options(rest, client_only_options(config))}"
    return spec


def make_policy(spec: str, **ctx: Any) -> Policy:
    """Build the policy ``spec`` names (grammar in the module docstring).

    ``ctx`` carries what a spec string cannot: ``action_dim`` (sweep, random, and shape
    checks of remote replies), ``actions`` (replay: an array (T, A), or a mapping of
    arrays picked with ``key=``), ``seed`` (default seed of wrappers and open-loop policies),
    ``device`` (where policies with weights load unless their spec names one; default auto).
    """
    spec = spec.strip()
    if m := _WRAPPER.match(spec):
        from wpe.policies import wrappers

        kind, args, inner = m.groups()
        positional, options = parse_options(args, ",", spec)
        inner_policy = make_policy(inner, **wrappers.inner_context(kind, ctx))
        return wrappers.build(kind, spec, positional, options, inner_policy, ctx)
    scheme, colon, rest = spec.partition(":")
    if not colon:
        raise PolicyError(spec, BAD_SPEC, "expected SCHEME:... or MODULE.PATH:FACTORY")
    if scheme in ("openpi", "http"):
        from wpe.policies import remote

        url, opts = split_url(rest, spec)
        return remote.build(scheme, spec, url, opts, ctx)
    if scheme in ("replay", "sweep", "random"):
        from wpe.policies import openloop

        args, opts = parse_options(rest, ",", spec)
        if args:
            raise PolicyError(spec, BAD_SPEC, f"{scheme} options must be key=value, got {args}")
        return openloop.build(scheme, spec, opts, ctx)
    if scheme == "bc":
        from wpe.policies import bc

        path, opts = split_url(rest, spec)
        return bc.build(spec, path, opts, ctx)
    if scheme == "suite":
        from wpe.policies.suite import policy_spec

        name, opts = split_url(rest, spec)
        return make_policy(policy_spec(spec, name, opts), **ctx)
    target = rest if scheme == "py" else spec
    if m := _IMPORT.match(target):
        from wpe.policies import adapters

        module, factory, query = m.groups()
        _, opts = split_url("?" + (query or ""), spec)
        return adapters.from_import_path(module, factory, opts, spec)
    hint = f" ({scheme} is a wrapper: {scheme}(...):SPEC)" if scheme in _WRAPPERS else ""
    raise PolicyError(
        spec,
        BAD_SPEC,
        f"unknown scheme {scheme!r}{hint}; expected one of {list(_SCHEMES)} or MODULE.PATH:FACTORY[?k=v]",
    )
