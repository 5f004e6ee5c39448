"""Clients for policies served over the network: openpi's websocket protocol and an
OpenVLA-style HTTP JSON ``/act`` endpoint.

Wire formats, as in their reference implementations:

* openpi (``openpi_client.msgpack_numpy`` / ``websocket_client_policy``): msgpack; a numpy
  array is a map ``{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str,
  b"shape": shape}`` (scalars ``{b"__npgeneric__": True, b"data": item, b"dtype": ...}``).
  The server sends a metadata map first; each observation map is answered by a map holding
  ``actions`` (horizon, dim), or by a text frame with a traceback on error.
* OpenVLA (``vla-scripts/deploy.py``, via ``json_numpy``): JSON; an array is
  ``{"__numpy__": base64 of the raw bytes, "dtype": numpy descr, "shape": [...]}``. The
  request is ``{"image": (H, W, 3) uint8, "instruction": str, "unnorm_key": str}``; the
  reply is the action array itself (or the JSON string ``"error"``).

We implement both encodings here rather than depend on openpi-client (it pins numpy<2). Unlike
the reference decoders, ours trust no reply: only bool, integer and float arrays whose bytes
match their shape are decoded (an object array over a server's bytes would crash the process);
anything else raises ArrayDecodeError, which the policies report as PolicyError(BAD_REPLY).
"""

from __future__ import annotations

import base64
import http.client
import json
import math
import os
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np
from numpy.lib.format import dtype_to_descr

from wpe.data.resize import resize_image
from wpe.policies.base import (
    BAD_REPLY,
    BAD_SPEC,
    CLIENT_ONLY,
    DISCONNECT,
    SERVER_ERROR,
    TIMEOUT,
    WRONG_SHAPE,
    Policy,
    PolicyError,
    configure,
    parse_value,
    validate_actions,
)
from wpe.secrets import scrub_spec

# --- encodings --------------------------------------------------------------------------

# A server's reply is untrusted bytes. Only plain numbers are decoded: numpy would read an object
# array's bytes as pointers (a crash), and structured, complex, string and datetime arrays are no
# actions. Byte order is the sender's choice (decoded arrays are native-endian); a bool is one
# byte, 0 or 1. An array may hold at most MAX_ARRAY_BYTES, however its shape is padded with zeros.
MAX_ARRAY_BYTES = 256 * 2**20
MAX_MESSAGE_BYTES = 2 * MAX_ARRAY_BYTES  # one reply: the actions and a little metadata
MAX_NDIM = 32
_ITEMSIZES = {"b": (1,), "i": (1, 2, 4, 8), "u": (1, 2, 4, 8), "f": (2, 4, 8)}  # no long double
_KIND_NAMES = {"O": "object", "V": "void", "c": "complex", "S": "bytes", "U": "str", "M": "datetime", "m": "timedelta"}


class ArrayDecodeError(ValueError):
    """An encoded array we refuse to decode; the message names what was wrong."""


def _short(value: Any, n: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= n else text[: n - 3] + "..."


def _allowed_dtype(spec: Any) -> np.dtype:
    """The dtype a string such as ``'<f4'`` names, if it is bool, an integer or a float."""
    if isinstance(spec, bytes):
        spec = spec.decode("ascii", errors="replace")
    if not isinstance(spec, str):
        raise ArrayDecodeError(f"array dtype must be a string such as '<f4', got {type(spec).__name__} {_short(spec)}")
    try:
        dt = np.dtype(spec) if len(spec) <= 32 else None
    except Exception:  # TypeError, ValueError, ...: whatever numpy makes of a stranger's string
        dt = None
    if dt is None:
        raise ArrayDecodeError(f"array dtype {_short(spec)} is not a numpy dtype")
    if dt.names is not None or dt.shape or dt.itemsize not in _ITEMSIZES.get(dt.kind, ()):
        kind = "structured" if dt.names is not None else "subarray" if dt.shape else _KIND_NAMES.get(dt.kind, str(dt))
        raise ArrayDecodeError(
            f"array dtype {_short(spec)} ({kind}) is refused: only bool, int8-64, uint8-64 and "
            "float16/32/64 arrays are decoded"
        )
    return dt


def _decode_array(data: Any, dtype: Any, shape: Any) -> np.ndarray:
    """A native-endian, writable copy of the array ``data`` encodes, after checking that the dtype
    is plain numbers, the shape non-negative ints within the size limit, and the byte count exact."""
    dt = _allowed_dtype(dtype)
    if not isinstance(shape, list | tuple) or len(shape) > MAX_NDIM or not all(type(d) is int for d in shape):
        raise ArrayDecodeError(f"array shape must be a list of at most {MAX_NDIM} ints, got {_short(shape)}")
    shape = tuple(shape)
    if any(d < 0 for d in shape):
        raise ArrayDecodeError(f"array shape {_short(shape)} has a negative dimension")
    span = math.prod(max(d, 1) for d in shape) * dt.itemsize  # bounds the dims of empty arrays too
    if span > MAX_ARRAY_BYTES:
        raise ArrayDecodeError(
            f"array shape {_short(shape)} of dtype {dt.str} is too large: {span} bytes, "
            f"over the limit of {MAX_ARRAY_BYTES}"
        )
    if not isinstance(data, bytes):
        raise ArrayDecodeError(f"array data must be bytes, got {type(data).__name__}")
    need = math.prod(shape) * dt.itemsize
    if len(data) != need:
        raise ArrayDecodeError(f"array data is {len(data)} bytes, but shape {shape} of dtype {dt.str} needs {need}")
    if dt.kind == "b" and data.translate(None, b"\x00\x01"):
        raise ArrayDecodeError("bool array data holds bytes other than 0 and 1")
    return np.frombuffer(data, dtype=dt).reshape(shape).astype(dt.newbyteorder("="))


def _decode_scalar(item: Any, dtype: Any) -> np.generic:
    dt = _allowed_dtype(dtype)
    if type(item) not in (bool, int, float):
        raise ArrayDecodeError(f"scalar data must be a number, got {type(item).__name__} {_short(item)}")
    # NumPy 1.x wraps an out-of-range Python int (np.uint8(-1) == 255, with a DeprecationWarning); 2.x raises
    if dt.kind in "iu" and type(item) is int and not np.iinfo(dt).min <= item <= np.iinfo(dt).max:
        raise ArrayDecodeError(f"scalar {_short(item)} does not fit dtype {dt.str}")
    try:
        return dt.type(item)
    except (OverflowError, ValueError, TypeError):
        raise ArrayDecodeError(f"scalar {_short(item)} does not fit dtype {dt.str}") from None


def _pack_numpy(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in "VOc":
        raise TypeError(f"cannot send numpy dtype {obj.dtype} (object, void and complex are unsupported)")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot msgpack {type(obj).__name__}")


def _unpack_numpy(obj: dict) -> Any:
    def get(key: str) -> Any:
        # openpi packs these keys as bytes; accept str keys too, as openpi's decoder does.
        for k in (key.encode(), key):
            if k in obj:
                return obj[k]
        raise ArrayDecodeError(f"encoded array has no {key!r} field")

    if b"__ndarray__" in obj or "__ndarray__" in obj:
        return _decode_array(get("data"), get("dtype"), get("shape"))
    if b"__npgeneric__" in obj or "__npgeneric__" in obj:
        return _decode_scalar(get("data"), get("dtype"))
    return obj


# msgpack's errors that carry no message of their own.
_MSGPACK_ERRORS = {
    msgpack.exceptions.FormatError: "not msgpack",
    msgpack.exceptions.StackError: "maps or arrays nested deeper than msgpack's limit",
}


def msgpack_dumps(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_pack_numpy)


def msgpack_loads(data: bytes) -> Any:
    """Decode openpi's msgpack; a refused array raises ArrayDecodeError (a ValueError)."""
    return msgpack.unpackb(data, object_hook=_unpack_numpy)


def _json_numpy_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic):
        a = np.asarray(obj)  # tobytes() is C order whatever the layout
        return {"__numpy__": base64.b64encode(a.tobytes()).decode(), "dtype": dtype_to_descr(a.dtype), "shape": a.shape}
    raise TypeError(f"Object of type {type(obj).__name__} is not JSON serializable")


def _json_numpy_hook(d: dict) -> Any:
    if "__numpy__" in d:
        text, dtype, shape = d["__numpy__"], d.get("dtype"), d.get("shape")
        if not isinstance(text, str):
            raise ArrayDecodeError(f"array data must be a base64 string, got {type(text).__name__}")
        if len(text) > (MAX_ARRAY_BYTES + 2) // 3 * 4 + 4:  # before decoding it
            raise ArrayDecodeError(
                f"array data is {len(text)} base64 characters, over the limit of {MAX_ARRAY_BYTES} bytes"
            )
        try:
            data = base64.b64decode(text)
        except ValueError as exc:  # binascii.Error
            raise ArrayDecodeError(f"array data is not base64 ({exc})") from None
        a = _decode_array(data, dtype, shape)
        return a if a.ndim else a[()]  # shape [] is a scalar, as json_numpy encodes np.generic
    return d


def json_numpy_dumps(obj: Any) -> str:
    return json.dumps(obj, default=_json_numpy_default)


def json_numpy_loads(text: str | bytes) -> Any:
    """Decode json_numpy; a refused array raises ArrayDecodeError (a ValueError)."""
    return json.loads(text, object_hook=_json_numpy_hook)


# --- observations -----------------------------------------------------------------------


def _size(resize: int | str | None) -> tuple[int, int] | None:
    if resize is None:
        return None
    if isinstance(resize, int):
        return resize, resize
    h, _, w = str(resize).lower().partition("x")
    try:
        return int(h), int(w or h)
    except ValueError:
        raise ValueError(f"resize must be N or HxW (e.g. 224x224), got {resize!r}") from None


def _newest_frame(frames: np.ndarray, size: tuple[int, int] | None, pad: bool) -> np.ndarray:
    f = np.asarray(frames)
    if f.ndim != 4 or f.shape[-1] != 3 or f.dtype != np.uint8 or not len(f):
        raise ValueError(f"expected uint8 frames of shape (n, H, W, 3) with n >= 1, got {f.dtype} {f.shape}")
    return f[-1] if size is None else resize_image(f[-1], size, pad)


# --- openpi websocket -------------------------------------------------------------------

# The observations openpi's example servers expect (``examples/*/main.py`` and the input transforms
# in ``src/openpi/policies/*_policy.py``): uint8 images resized with padding to 224x224, a float
# state. Cameras our environments do not render are filled (``fill``); a state the environment
# does not have (the world model) is zeros. Actions come back 7- (LIBERO), 8- (DROID) or 14-dim (ALOHA).
OPENPI_PRESETS: dict[str, dict[str, Any]] = {
    "libero": {
        "image_key": "observation/image",
        "cameras": "observation/wrist_image",
        "state_key": "observation/state:8",
        "layout": "hwc",
        "resize": 224,
        "nest": None,
    },
    "droid": {
        "image_key": "observation/exterior_image_1_left",
        "cameras": "observation/wrist_image_left",
        "state_key": "observation/joint_position:7,observation/gripper_position:1",
        "layout": "hwc",
        "resize": 224,
        "nest": None,
    },
    "aloha": {
        "image_key": "images/cam_high",
        "cameras": "images/cam_left_wrist,images/cam_right_wrist",
        "state_key": "state:14",
        "layout": "chw",
        "resize": 224,
        "nest": "/",
    },
}
_FILLS = ("zeros", "copy")
_LAYOUTS = ("hwc", "chw")


def _items(option: str, text: Any) -> list[tuple[str, str | None]]:
    """``KEY[:VALUE],KEY[:VALUE]`` -> [(KEY, VALUE or None)]; none or empty is no items."""
    if text is None:
        return []
    out = []
    for part in filter(None, (p.strip() for p in str(text).split(","))):
        key, colon, value = part.partition(":")
        if not key.strip():
            raise ValueError(f"{option}: empty key in {text!r}; expected KEY or KEY:VALUE, comma-separated")
        out.append((key.strip(), value.strip() if colon else None))
    return out


@dataclass(frozen=True)
class ActionDims:
    """Which dimensions of a server's actions the environment gets, in order: a stock checkpoint
    answers its robot's actions (openpi LIBERO 7, DROID 8, ALOHA 14 values), and ``0,1,2,6``
    passes on LIBERO's xyz deltas and gripper as Meta-World's 4. None passes them all."""

    dims: tuple[int, ...] | None = None

    @classmethod
    def parse(cls, value: int | str | None) -> ActionDims:
        if value is None:
            return cls(None)
        parts = [p.strip() for p in str(value).split(",")]
        if not all(p.isdigit() for p in parts):
            raise ValueError(f"action_dims: expected dimension indices such as 0,1,2,6, got {value!r}")
        return cls(tuple(int(p) for p in parts))

    def pick(self, actions: Any, action_dim: int | None, name: str) -> np.ndarray:
        """The server's ``actions`` checked (`validate_actions`), then cut to these dimensions."""
        if self.dims is None:
            return validate_actions(actions, action_dim, name)
        a = validate_actions(actions, None, name)
        if max(self.dims) >= a.shape[1]:
            raise PolicyError(
                name, WRONG_SHAPE, f"action_dims picks dim {max(self.dims)}, but the server's actions have {a.shape[1]}"
            )
        return validate_actions(a[:, list(self.dims)], action_dim, name)


@dataclass
class OpenPIConfig:
    """How our observation maps onto the server's keys.

    ``preset`` (``libero``, ``droid``, ``aloha``) sets the options of openpi's example server of
    that name (`OPENPI_PRESETS`); options given beside it override the preset's. Without a preset
    the client sends the newest frame, the state and the prompt under openpi's LIBERO key names.

    * ``image_key``: where the newest frame goes. ``cameras``: more image keys,
      ``KEY[:zeros|copy],...``, filled with black or with a copy of the main view (default ``fill``).
    * ``layout``: ``hwc`` or ``chw`` (channels first) for every image; images stay uint8.
      ``resize`` is ``N`` or ``HxW`` (with ``pad``: keep the aspect ratio and pad with black).
    * ``state_key``: ``KEY`` sends the environment's state as it is (left out where there is
      none); ``KEY:N,KEY:N,...`` sends a float32 vector of the sizes' sum, split across those
      keys in order: the environment's state cut or zero-padded to that size, zeros where there is
      no state. ``none`` leaves the state out.
    * ``extra``: constant fields, ``KEY:VALUE,...`` (values parsed like option values).
    * ``nest``: a separator that makes keys nested maps (``nest=/``: ``images/cam_high`` is
      ``{"images": {"cam_high": ...}}``); none sends flat keys.
    * ``action_dims``: the dimensions of the server's actions to pass on, in order (`ActionDims`).

    ``timeout`` is seconds per reply; the API key, if any, is read from the environment variable
    ``api_key_env`` so it never appears in a spec.
    """

    preset: str | None = None
    image_key: str = "observation/image"
    cameras: str | None = None
    fill: str = "zeros"
    layout: str = "hwc"
    state_key: str | None = "observation/state"
    extra: str | None = None
    nest: str | None = None
    prompt_key: str = "prompt"
    actions_key: str = "actions"
    action_dims: int | str | None = None
    resize: int | str | None = None
    pad: bool = True
    # Client-only (CLIENT_ONLY): how we talk to the server, not which policy it is; left out of
    # the policy's identity (wpe.policies.factory.policy_identity), so changing them resumes a run.
    timeout: float = field(default=30.0, metadata=CLIENT_ONLY)
    connect_timeout: float = field(default=10.0, metadata=CLIENT_ONLY)
    api_key_env: str | None = field(default=None, metadata=CLIENT_ONLY)
    action_dim: int | None = None

    def __post_init__(self) -> None:
        if self.preset is not None and self.preset not in OPENPI_PRESETS:
            raise ValueError(f"preset: unknown preset {self.preset!r}; expected one of {sorted(OPENPI_PRESETS)}")
        self.size = _size(self.resize)
        self.dims = ActionDims.parse(self.action_dims)
        if self.timeout <= 0 or self.connect_timeout <= 0:
            raise ValueError(f"timeouts must be positive, got {self.timeout}, {self.connect_timeout}")
        if self.fill not in _FILLS:
            raise ValueError(f"fill: expected one of {list(_FILLS)}, got {self.fill!r}")
        if str(self.layout).lower() not in _LAYOUTS:
            raise ValueError(f"layout: expected one of {list(_LAYOUTS)}, got {self.layout!r}")
        self.layout = str(self.layout).lower()
        if self.nest is not None and (not isinstance(self.nest, str) or not self.nest):
            raise ValueError(f"nest: expected a separator such as '/' or none, got {self.nest!r}")
        self.image_key, self.prompt_key = str(self.image_key), str(self.prompt_key)
        self.camera_fills: list[tuple[str, str]] = []
        for key, fill in _items("cameras", self.cameras):
            if fill is not None and fill not in _FILLS:
                raise ValueError(f"cameras: fill of {key!r} must be one of {list(_FILLS)}, got {fill!r}")
            self.camera_fills.append((key, fill or self.fill))
        self.state_parts: list[tuple[str, int | None]] = []
        for key, n in _items("state_key", self.state_key):
            if n is not None and not (n.isdigit() and int(n) > 0):
                raise ValueError(f"state_key: size of {key!r} must be a positive int, got {n!r}")
            self.state_parts.append((key, None if n is None else int(n)))
        sized = [n is not None for _, n in self.state_parts]
        if sized and (any(sized) != all(sized) or (not any(sized) and len(sized) > 1)):
            raise ValueError(
                f"state_key: expected one KEY (the state as it is) or KEY:N,KEY:N,... (every key sized), "
                f"got {self.state_key!r}"
            )
        self.state_size = sum(n for _, n in self.state_parts) if all(sized) and self.state_parts else None
        self.extra_fields: dict[str, Any] = {}
        for key, value in _items("extra", self.extra):
            if value is None:
                raise ValueError(f"extra: {key!r} has no value; expected KEY:VALUE, comma-separated")
            self.extra_fields[key] = parse_value(value)
        keys = [self.image_key, *(k for k, _ in self.camera_fills), *(k for k, _ in self.state_parts)]
        keys += [*self.extra_fields, self.prompt_key]
        if dup := sorted({k for k in keys if keys.count(k) > 1}):
            raise ValueError(f"key(s) {dup} are given twice among image_key, cameras, state_key, extra, prompt_key")
        _nest(dict.fromkeys(keys), self.nest)  # refuses a key that is both a field and a map


def _nest(flat: dict[str, Any], sep: str | None) -> dict[str, Any]:
    """``{"a/b": x}`` -> ``{"a": {"b": x}}`` with ``sep="/"``; flat keys as they are without one."""
    if sep is None:
        return dict(flat)
    out: dict[str, Any] = {}
    for key, value in flat.items():
        *parents, leaf = key.split(sep)
        node = out
        for i, p in enumerate(parents):
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"nest: key {key!r} nests under {sep.join(parents[: i + 1])!r}, which is a field")
        if not leaf or not all(parents):
            raise ValueError(f"nest: key {key!r} has an empty part between separators {sep!r}")
        if leaf in node:
            raise ValueError(f"nest: key {key!r} names a map that other keys nest under")
        node[leaf] = value
    return out


def openpi_config(opts: dict[str, Any], spec: str) -> OpenPIConfig:
    """The config of an ``openpi:`` spec: its preset's options, overridden by those given."""
    preset = opts.get("preset")
    if preset is not None and preset not in OPENPI_PRESETS:
        raise PolicyError(
            spec, BAD_SPEC, f"preset: unknown preset {preset!r}; expected one of {sorted(OPENPI_PRESETS)}"
        )
    return configure(OpenPIConfig, {**OPENPI_PRESETS.get(preset, {}), **opts}, spec)


class OpenPIPolicy(Policy):
    """Client of an openpi ``WebsocketPolicyServer``. Connects at first use; on a dropped
    connection reconnects once and resends, then raises PolicyError(DISCONNECT)."""

    def __init__(self, url: str, config: OpenPIConfig, name: str = "openpi"):
        if not url.startswith(("ws://", "wss://")):
            raise PolicyError(name, BAD_SPEC, f"expected a ws:// or wss:// URL, got {url!r}")
        self.url, self.config, self.name = url, config, name
        self._ws: Any = None
        self.metadata: dict | None = None

    def _connect(self) -> None:
        from websockets.sync.client import connect

        c = self.config
        headers = None
        if c.api_key_env:
            key = os.environ.get(c.api_key_env)
            if not key:
                raise PolicyError(self.name, BAD_SPEC, f"environment variable {c.api_key_env} (api_key_env) is not set")
            headers = {"Authorization": f"Api-Key {key}"}
        # proxy=None: policy servers sit on the LAN or an ssh tunnel, never behind the
        # registry proxy a machine's environment may name.
        try:
            ws = connect(
                self.url,
                compression=None,
                max_size=MAX_MESSAGE_BYTES,  # a bigger message closes the connection: a disconnect error row
                open_timeout=c.connect_timeout,
                additional_headers=headers,
                proxy=None,
                legacy=True,  # we own the connection's lifetime (reconnects, close())
            )
        except TimeoutError:
            raise self._connect_timeout("complete the websocket handshake") from None
        try:
            first = ws.recv(timeout=c.connect_timeout)
        except TimeoutError:
            ws.close()
            raise self._connect_timeout("send its metadata after the handshake") from None
        except BaseException:
            ws.close()
            raise
        self._ws = ws
        self.metadata = self._decode(first, "metadata")

    def _connect_timeout(self, what: str) -> PolicyError:
        # Connecting has its own limit: a reply's (timeout) would misname how long we waited.
        seconds = self.config.connect_timeout
        return PolicyError(self.name, TIMEOUT, f"{self.url} did not {what} in {seconds} s (connect_timeout)")

    def _drop(self) -> None:
        if self._ws is not None:
            self._ws.close()
        self._ws = None

    def _decode(self, reply: Any, what: str) -> dict:
        if isinstance(reply, str):
            self._drop()  # openpi's server closes after sending a traceback
            lines = reply.strip().splitlines() or [""]
            raise PolicyError(self.name, SERVER_ERROR, f"server sent an error instead of {what}: {lines[-1][:300]}")
        try:
            out = msgpack_loads(reply)
        except ArrayDecodeError as exc:
            raise PolicyError(self.name, BAD_REPLY, f"refused an array in the {what}: {exc}") from None
        except Exception as exc:
            why = _MSGPACK_ERRORS.get(type(exc)) or f"{type(exc).__name__}: {exc}"
            raise PolicyError(self.name, BAD_REPLY, f"undecodable {what} ({why}): {_short(reply)}") from None
        if not isinstance(out, dict):
            raise PolicyError(self.name, BAD_REPLY, f"expected a map as {what}, got {type(out).__name__}")
        decoded = {}
        for key, value in out.items():
            if isinstance(key, bytes):
                try:
                    key = key.decode()
                except UnicodeDecodeError:
                    raise PolicyError(self.name, BAD_REPLY, f"{what} map key {_short(key)} is not UTF-8") from None
            decoded[key] = value
        return decoded

    def _refused(self, status: int) -> PolicyError:
        """A server that answers the handshake with an HTTP error is up and has said no: retrying
        will not help, so it is no disconnect. 401/403 usually mean a missing or refused key."""
        why = f"{self.url} refused the websocket connection with HTTP {status}"
        if status in (401, 403):
            why += (
                f"; the key in ${self.config.api_key_env} (api_key_env) was refused"
                if self.config.api_key_env
                else "; no key was sent: put it in an environment variable and name it with api_key_env=VAR"
            )
        return PolicyError(self.name, SERVER_ERROR, why)

    def _roundtrip(self, data: bytes) -> Any:
        from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus

        for attempt in (1, 2):
            try:
                if self._ws is None:
                    self._connect()
                self._ws.send(data)
                return self._ws.recv(timeout=self.config.timeout)
            except InvalidStatus as exc:
                raise self._refused(exc.response.status_code) from None
            except TimeoutError:
                self._drop()  # a late reply would otherwise answer the next request
                raise PolicyError(self.name, TIMEOUT, f"no reply from {self.url} in {self.config.timeout} s") from None
            except (ConnectionClosed, InvalidHandshake, OSError) as exc:
                self._drop()
                if attempt == 2:
                    raise PolicyError(
                        self.name, DISCONNECT, f"lost {self.url} and could not reconnect: {type(exc).__name__}: {exc}"
                    ) from None
        raise AssertionError("unreachable")

    def reset(self, instruction: str, seed: int | None = None) -> None:
        """Nothing to do: openpi servers keep no per-episode state."""

    def observation(self, frames: np.ndarray, instruction: str, state: np.ndarray | None = None) -> dict[str, Any]:
        """The map sent to the server (see `OpenPIConfig`)."""
        c = self.config
        main = _newest_frame(frames, c.size, c.pad)
        images = {c.image_key: main}
        for key, fill in c.camera_fills:
            images[key] = np.zeros_like(main) if fill == "zeros" else main.copy()
        obs: dict[str, Any] = {
            k: np.ascontiguousarray(v.transpose(2, 0, 1)) if c.layout == "chw" else v for k, v in images.items()
        }
        if c.state_size is not None:
            vector = np.zeros(c.state_size, np.float32)
            if state is not None:
                s = np.asarray(state, dtype=np.float32).ravel()[: c.state_size]
                vector[: len(s)] = s
            offsets = np.cumsum([0] + [n for _, n in c.state_parts])
            for (key, _), a, b in zip(c.state_parts, offsets[:-1], offsets[1:]):
                obs[key] = vector[a:b].copy()
        elif c.state_parts and state is not None:
            obs[c.state_parts[0][0]] = np.asarray(state, dtype=np.float32)
        obs.update(c.extra_fields)
        obs[c.prompt_key] = instruction
        return _nest(obs, c.nest)

    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray | None = None) -> np.ndarray:
        c = self.config
        obs = self.observation(frames, instruction, state)
        reply = self._decode(self._roundtrip(msgpack_dumps(obs)), "actions")
        if c.actions_key not in reply:
            raise PolicyError(self.name, BAD_REPLY, f"reply has no {c.actions_key!r}; keys: {sorted(map(str, reply))}")
        return c.dims.pick(reply[c.actions_key], c.action_dim, self.name)

    def close(self) -> None:
        self._drop()


# --- HTTP JSON /act ---------------------------------------------------------------------


@dataclass
class HttpConfig:
    """OpenVLA ``deploy.py`` payload by default; ``state_key`` adds the state under that
    name; ``action_key`` names the reply field when the server wraps the action in a map;
    ``action_dims`` as in `OpenPIConfig`."""

    image_key: str = "image"
    instruction_key: str = "instruction"
    state_key: str | None = None
    unnorm_key: str | None = None
    action_key: str | None = None
    action_dims: int | str | None = None
    resize: int | str | None = None
    pad: bool = True
    timeout: float = field(default=30.0, metadata=CLIENT_ONLY)  # client-only, as in OpenPIConfig
    action_dim: int | None = None

    def __post_init__(self) -> None:
        self.size = _size(self.resize)
        self.dims = ActionDims.parse(self.action_dims)
        if self.timeout <= 0:
            raise ValueError(f"timeout must be positive, got {self.timeout}")


class HttpPolicy(Policy):
    """POSTs one JSON request per step; retries once on a refused or dropped connection."""

    def __init__(self, url: str, config: HttpConfig, name: str = "http"):
        if not url.startswith(("http://", "https://")):
            raise PolicyError(name, BAD_SPEC, f"expected an http:// or https:// URL, got {url!r}")
        self.url, self.config, self.name = url, config, name
        self._opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # see OpenPIPolicy

    def reset(self, instruction: str, seed: int | None = None) -> None:
        """Nothing to do: the /act protocol is stateless."""

    def _post(self, body: bytes) -> bytes:
        request = urllib.request.Request(self.url, data=body, headers={"Content-Type": "application/json"})
        for attempt in (1, 2):
            try:
                with self._opener.open(request, timeout=self.config.timeout) as response:
                    return response.read()
            except urllib.error.HTTPError as exc:
                text = exc.read()[:300].decode(errors="replace")
                raise PolicyError(self.name, SERVER_ERROR, f"HTTP {exc.code} from {self.url}: {text}") from None
            except (TimeoutError, urllib.error.URLError, http.client.HTTPException, OSError) as exc:
                reason = getattr(exc, "reason", exc)
                if isinstance(reason, TimeoutError):
                    message = f"no reply from {self.url} in {self.config.timeout} s"
                    raise PolicyError(self.name, TIMEOUT, message) from None
                if attempt == 2:
                    raise PolicyError(self.name, DISCONNECT, f"{self.url}: {type(reason).__name__}: {reason}") from None
        raise AssertionError("unreachable")

    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray | None = None) -> np.ndarray:
        c = self.config
        payload: dict[str, Any] = {c.image_key: _newest_frame(frames, c.size, c.pad), c.instruction_key: instruction}
        if c.unnorm_key is not None:
            payload["unnorm_key"] = c.unnorm_key
        if c.state_key is not None and state is not None:
            payload[c.state_key] = np.asarray(state, dtype=np.float32)
        raw = self._post(json_numpy_dumps(payload).encode())
        try:
            reply = json_numpy_loads(raw)
        except ArrayDecodeError as exc:
            raise PolicyError(self.name, BAD_REPLY, f"refused an array in the reply: {exc}") from None
        except (ValueError, RecursionError) as exc:  # RecursionError: JSON nested too deep
            raise PolicyError(self.name, BAD_REPLY, f"reply is not JSON ({exc}): {raw[:100]!r}") from None
        if isinstance(reply, str):  # deploy.py answers "error" when inference raised
            raise PolicyError(self.name, SERVER_ERROR, f"server answered {reply[:300]!r}")
        if isinstance(reply, dict):
            keys = [c.action_key] if c.action_key else ["action", "actions"]
            found = [k for k in keys if k in reply]
            if not found:
                raise PolicyError(self.name, BAD_REPLY, f"reply has none of {keys}; keys: {sorted(reply)}")
            reply = reply[found[0]]
        return c.dims.pick(reply, c.action_dim, self.name)


def build(scheme: str, spec: str, url: str, opts: dict[str, Any], ctx: dict[str, Any]) -> Policy:
    if "action_dim" in ctx:
        opts.setdefault("action_dim", ctx["action_dim"])
    name = scrub_spec(spec)
    if scheme == "openpi":
        return OpenPIPolicy(url, openpi_config(opts, spec), name)
    return HttpPolicy(url, configure(HttpConfig, opts, spec), name)
