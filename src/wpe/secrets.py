"""Credential scrubbing: policy specs and error messages may carry API keys, tokens or URL
passwords; whatever is stored, logged or printed goes through ``scrub_spec`` first.

It stands alone (no other wpe import) so the results store, the policies and the command line
can all use it without depending on one another.
"""

from __future__ import annotations

import re

_SECRET_NAME = (
    r"(?:api_?key|access_key|secret_key|private_key|key|\w*token\w*|\w*secret\w*|\w*passw(?:or)?d\w*|auth\w*)"
)
# A value runs to the next separator; a colon right before a space or the end is the message's
# ("...?api_key=X: gave up"), not the value's.
_SECRET_OPT = re.compile(rf"(?i)(?<![\w])({_SECRET_NAME})=([^&,()\s]*?)(?=:?(?:[&,()\s]|$))")
_URL_USERINFO = re.compile(r"(?i)(\w+://)[^/@\s]+@")
_TOKEN_SHAPES = re.compile(r"\b(?:sk-[\w-]{8,}|hf_\w{8,}|gh[pousr]_\w{8,}|xox[abp]-[\w-]{8,})")


def scrub_spec(spec: str) -> str:
    """Spec with credentials masked, for storing or logging: values of key/token/secret/
    password/auth options, URL user-info and token-shaped words become ``***``.

    Data-key options such as ``unnorm_key`` or ``image_key`` are kept: they change the policy.
    """
    out = _SECRET_OPT.sub(lambda m: f"{m.group(1)}=***", spec)
    out = _URL_USERINFO.sub(lambda m: f"{m.group(1)}***@", out)
    return _TOKEN_SHAPES.sub("***", out)
