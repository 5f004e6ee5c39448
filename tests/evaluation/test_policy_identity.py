"""A policy's identity (the ``policy`` of the results store's keys) leaves out client-only options:
changing a time-out resumes an evaluation, changing what the policy does starts a new one."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parents[1] / "policies"))

import policy_servers  # noqa: E402

from wpe.evaluation.evaluate import EvalConfig, EvaluationError, evaluate  # noqa: E402
from wpe.evaluation.store import ResultStore  # noqa: E402
from wpe.policies.base import client_only_options  # noqa: E402
from wpe.policies.factory import policy_identity  # noqa: E402
from wpe.policies.remote import HttpConfig, OpenPIConfig  # noqa: E402

MW_ACTION_DIM = 4  # Meta-World
openpi_server, http_server = policy_servers.openpi_server, policy_servers.http_server  # fixtures


def test_the_client_only_options():
    assert client_only_options(OpenPIConfig) == {"timeout", "connect_timeout", "api_key_env"}
    assert client_only_options(HttpConfig) == {"timeout"}


@pytest.mark.parametrize(
    ("spec", "identity"),
    [
        ("openpi:ws://h:8000?timeout=5", "openpi:ws://h:8000"),
        ("openpi:ws://h:8000", "openpi:ws://h:8000"),
        (
            "openpi:ws://h:8000?connect_timeout=2&resize=224x224&api_key_env=K&timeout=5&preset=droid",
            "openpi:ws://h:8000?resize=224x224&preset=droid",
        ),
        ("  noise(0.3):openpi:ws://h:8000?timeout=5 ", "noise(0.3):openpi:ws://h:8000"),
        (
            "noise(0.3,seed=1):chunk(4):openpi:ws://h:8000?resize=224x224&timeout=5",
            "noise(0.3,seed=1):chunk(4):openpi:ws://h:8000?resize=224x224",
        ),
        ("http:http://h/act?timeout=2&unnorm_key=bridge_orig", "http:http://h/act?unnorm_key=bridge_orig"),
        ("chunk(2):http:http://h/act?timeout=2", "chunk(2):http:http://h/act"),
        # Other schemes have no client-only options; "timeout" there is the factory's own business.
        ("random:", "random:"),
        ("eval_policies:faulty?mode=raise&timeout=3", "eval_policies:faulty?mode=raise&timeout=3"),
    ],
)
def test_identity_drops_client_only_options_only(spec, identity):
    assert policy_identity(spec) == identity
    assert policy_identity(identity) == identity


def test_real_options_stay_part_of_the_identity():
    base = "openpi:ws://h:8000?timeout=5"
    others = [
        "openpi:ws://h:8000?preset=droid&timeout=5",
        "openpi:ws://h:8000?timeout=5&resize=224",
        "chunk(4):openpi:ws://h:8000?timeout=5",
        "openpi:ws://h:9000?timeout=5",
    ]
    assert len({policy_identity(s) for s in [base, *others]}) == 5


def _policies(store: Path) -> list[str]:
    with ResultStore(store) as s:
        return sorted({r.key.policy for r in s.results()})


def _cfg(*policies: str) -> EvalConfig:
    return EvalConfig(policies=policies, tasks=("reach-v3",), episodes=2, max_steps=8, batch_size=2, save_videos=False)


def test_a_new_timeout_resumes_the_openpi_run(openpi_server, tmp_path):
    openpi_server.action_dim = MW_ACTION_DIM
    store = tmp_path / "s.db"
    url = openpi_server.url
    first = evaluate(_cfg(f"chunk(2):openpi:{url}?timeout=5&connect_timeout=5"), store, progress=False)
    assert first.ran == 2 and first.errors == 0
    asked = len(openpi_server.received)
    assert asked > 0
    again = evaluate(_cfg(f"chunk(2):openpi:{url}?timeout=30"), store, progress=False)
    assert again.ran == 0 and len(openpi_server.received) == asked  # nothing new was asked of the server
    assert again.estimates[f"chunk(2):openpi:{url}", "reach-v3"].n == 2
    assert _policies(store) == [f"chunk(2):openpi:{url}"]
    # A real option (the action chunk) is another policy: its episodes run.
    other = evaluate(_cfg(f"chunk(3):openpi:{url}?timeout=30"), store, progress=False)
    assert other.ran == 2 and len(openpi_server.received) > asked
    assert _policies(store) == [f"chunk(2):openpi:{url}", f"chunk(3):openpi:{url}"]


def test_a_new_timeout_resumes_the_http_run(http_server, tmp_path):
    # The OpenVLA-style test server answers 7 values, Meta-World takes 4: every episode is a
    # wrong_shape error row, stored like any outcome, so resuming finds them done.
    store = tmp_path / "s.db"
    url = http_server.url
    first = evaluate(_cfg(f"http:{url}?timeout=5"), store, progress=False)
    assert first.ran == 2 and first.error_reasons == {"wrong_shape": 2}
    asked = len(http_server.received)
    again = evaluate(_cfg(f"http:{url}?timeout=30"), store, progress=False)
    assert again.ran == 0 and len(http_server.received) == asked
    assert _policies(store) == [f"http:{url}"]


def test_specs_differing_only_in_client_options_are_one_policy(openpi_server, tmp_path):
    url = openpi_server.url
    with pytest.raises(EvaluationError, match="client-only options"):
        evaluate(_cfg(f"openpi:{url}?timeout=5", f"openpi:{url}?timeout=30"), tmp_path / "s.db", progress=False)
