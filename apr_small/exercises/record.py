"""Grading by record and replay: the student's function runs in the sandbox, its checker is judged outside.

Inside the grading sandbox (``$APR_GRADE_RECORD`` set: :func:`apr_small.config.grade_record`)
a checker call wraps the student's function in a :class:`Recorder`: every call the checker
makes of it appends one line to the record file, with a digest of the arguments, the value
returned (plain data only, :func:`encode`) or the exception raised, and what the call changed
in its arguments (a model put in eval mode, a tensor edited in place). The grader, outside
the sandbox, then runs the same checker again on a :class:`Replay`, which hands the recorded
results back call by call (:func:`judge`). Its verdict is the grade, so a checker redefined,
a tolerance edited or ``numpy`` patched in the student's kernel changes nothing.

The record file holds JSON lines::

    {"cell": "ex-01-hamilton-check_quat_mul"}        the grader's runner, before each code cell
    {"start": "check_quat_mul"}                       a checker call begins (+ "not_callable")
    {"call": 0, "args": "<sha256>", "result": {...}, "after": [...]}
    {"call": 1, "args": "<sha256>", "raised": {"type": "ValueError", "kind": "Exception", "message": "..."}}
    {"end": "check_quat_mul"}                         the checker call returned or raised
    {"event": "timeout", "cell": "...", "seconds": 600}   the runner: a cell ran past its limit

The student's process writes it, so nothing in it is trusted: at worst it holds what some
function could have returned on the checker's inputs, which is what the checker judges.
Values are plain data: ``None``, bools, ints, floats, strings, tensors and NumPy arrays (dtype,
shape and the raw little-endian bytes, base64), NumPy scalars, and tuples, lists and dicts of
those. A model the function returns is recorded as its weights and modes, and rebuilt from the
checker's own model of the same class (a copy with other weights, the answer the checkers of
chapter 8 ask for).
"""

from __future__ import annotations

import base64
import builtins
import hashlib
import io
import json
import math
import os
import random
from contextlib import redirect_stdout
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch

MAX_RECORD_BYTES = 64 << 20        # the record file: a larger one is refused whole
MAX_LINE_BYTES = 16 << 20          # one call; a larger result is recorded as "oversized"
MAX_NUMBERS = 4_000_000            # numbers in one recorded value
MAX_DEPTH = 16                     # nesting of tuples, lists and dicts
MAX_MESSAGE = 2000                 # characters of an exception's message
MAX_JACOBIAN = 4096                # entries of a result's gradient w.r.t. one argument

TORCH_DTYPES = {str(d).removeprefix("torch."): d for d in (
    torch.bool, torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64,
    torch.float16, torch.bfloat16, torch.float32, torch.float64)}
NUMPY_DTYPES = {"bool", "uint8", "uint16", "uint32", "uint64", "int8", "int16", "int32", "int64",
                "float16", "float32", "float64"}

NOT_PLAIN = ("return numbers, tensors, NumPy arrays, or tuples, lists and dicts of those (a model only as a "
             "copy of the one it was given)")


class Unrecordable(Exception):
    """A value the record cannot hold; the message says what it is."""


class ReplayError(BaseException):
    """The record cannot answer the trusted checker: the check scores 0 with this message.

    A ``BaseException`` so that the checker, which turns a student's ``Exception`` into its
    own message, lets it through to :func:`judge`.
    """


# ----------------------------------------------------------------------------- leaves and digests


def _leaves(value: Any, path: str = "", depth: int = 0) -> Iterator[tuple[str, Any]]:
    """``(path, value)`` of every tensor, array and model inside ``value`` (through tuples, lists, dicts)."""
    if isinstance(value, (torch.Tensor, np.ndarray, torch.nn.Module)):
        yield path, value
    elif depth < MAX_DEPTH and isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            yield from _leaves(item, f"{path}/{i}", depth + 1)
    elif depth < MAX_DEPTH and isinstance(value, dict):
        for key, item in value.items():
            yield from _leaves(item, f"{path}/{key!r}", depth + 1)


def _tensor_bytes(t: torch.Tensor) -> bytes:
    return t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()


def _feed(h, value: Any, depth: int = 0) -> None:
    """Hash ``value`` into ``h``: the same inputs give the same digest in any process."""
    if depth > MAX_DEPTH:
        h.update(b"<deep>")
    elif isinstance(value, torch.Tensor):
        h.update(f"T{value.dtype}{tuple(value.shape)}".encode())
        h.update(_tensor_bytes(value))
    elif isinstance(value, np.ndarray):
        h.update(f"A{value.dtype.str}{value.shape}".encode())
        h.update(value.tobytes() if value.dtype != object else repr(value).encode())
    elif isinstance(value, torch.nn.Module):
        h.update(f"M{type(value).__qualname__}".encode())
        for name, tensor in value.state_dict().items():
            h.update(name.encode())
            _feed(h, tensor, depth + 1)
        h.update(bytes(m.training for m in value.modules()))
    elif isinstance(value, (list, tuple)):
        h.update(f"{type(value).__name__}{len(value)}[".encode())
        for item in value:
            _feed(h, item, depth + 1)
        h.update(b"]")
    elif isinstance(value, dict):
        h.update(f"D{len(value)}{{".encode())
        for key in sorted(value, key=repr):
            _feed(h, key, depth + 1)
            _feed(h, value[key], depth + 1)
        h.update(b"}")
    elif isinstance(value, np.generic):
        h.update(f"S{value.dtype.str}".encode() + value.tobytes())
    elif value is None or isinstance(value, (bool, int, float, str, bytes, torch.dtype, torch.device)):
        h.update(f"{type(value).__name__}:{value!r};".encode())
    else:  # an object without a stable repr is known by its type only
        text = repr(value)
        h.update(f"O{type(value).__qualname__}:{'' if ' at 0x' in text else text};".encode())


def digest(value: Any) -> str:
    """The sha256 of ``value`` (tensors by dtype, shape and bytes; models by class, weights and modes)."""
    h = hashlib.sha256()
    _feed(h, value)
    return h.hexdigest()


# ----------------------------------------------------------------------------- encoding


def _raw(dtype: str, shape: tuple[int, ...], data: bytes) -> dict:
    return {"dtype": dtype, "shape": list(shape), "data": base64.b64encode(data).decode("ascii")}


def _encode_tensor(t: torch.Tensor) -> dict:
    dtype = str(t.dtype).removeprefix("torch.")
    if dtype not in TORCH_DTYPES:
        raise Unrecordable(f"a tensor of dtype {dtype}")
    if t.numel() > MAX_NUMBERS:
        raise Unrecordable(f"a tensor of {t.numel():,} numbers (too many to record)")
    return {"t": "tensor", **_raw(dtype, tuple(t.shape), _tensor_bytes(t)), "grad": bool(t.requires_grad)}


def _encode_array(a: np.ndarray) -> dict:
    if a.dtype.name not in NUMPY_DTYPES:
        raise Unrecordable(f"a NumPy array of dtype {a.dtype}")
    if a.size > MAX_NUMBERS:
        raise Unrecordable(f"a NumPy array of {a.size:,} numbers (too many to record)")
    return {"t": "ndarray", **_raw(a.dtype.name, a.shape, np.ascontiguousarray(a).astype(a.dtype.newbyteorder("<"),
                                                                                     copy=False).tobytes())}


def _encode_module(m: torch.nn.Module) -> dict:
    state = {}
    for name, tensor in m.state_dict().items():
        state[name] = _encode_tensor(tensor)
    return {"state": state, "training": [bool(x.training) for x in m.modules()]}


def _same_structure(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    if type(a) is not type(b):
        return False
    sa, sb = a.state_dict(), b.state_dict()
    return list(sa) == list(sb) and all(sa[k].shape == sb[k].shape and sa[k].dtype == sb[k].dtype for k in sa)


def encode(value: Any, args: Any = (), depth: int = 0) -> dict:
    """``value`` as plain JSON data; raises :class:`Unrecordable` naming what cannot be held.

    ``args``: the call's arguments, so that a returned model is recorded as the argument
    itself or as a copy of one of them.
    """
    if depth > MAX_DEPTH:
        raise Unrecordable(f"values nested more than {MAX_DEPTH} deep")
    if value is None or isinstance(value, (bool, int, str)):
        if isinstance(value, str) and len(value) > MAX_NUMBERS:
            raise Unrecordable(f"a string of {len(value):,} characters")
        return {"t": type(value).__name__, "v": value}
    if isinstance(value, float):
        return {"t": "float", "v": value if math.isfinite(value) else repr(value)}
    if isinstance(value, torch.Tensor):
        return _encode_tensor(value)
    if isinstance(value, np.ndarray):
        return _encode_array(value)
    if isinstance(value, np.generic):
        return {"t": "npscalar", **_encode_array(np.asarray(value))}
    if isinstance(value, (list, tuple)):  # torch.Size and named tuples are tuples
        return {"t": "list" if isinstance(value, list) else "tuple",
                "items": [encode(v, args, depth + 1) for v in value]}
    if isinstance(value, dict):
        return {"t": "dict", "items": [[encode(k, args, depth + 1), encode(v, args, depth + 1)]
                                       for k, v in value.items()]}
    if isinstance(value, torch.nn.Module):
        modules = [(p, m) for p, m in _leaves(args) if isinstance(m, torch.nn.Module)]
        for path, m in modules:
            if value is m:
                return {"t": "module", "arg": path}
        for path, m in modules:
            if _same_structure(value, m):
                return {"t": "module", "like": path, **_encode_module(value)}
        raise Unrecordable(f"a {type(value).__name__} that is not a copy of the model it was given (another class "
                           "or other parameters)")
    raise Unrecordable(f"a {type(value).__module__}.{type(value).__qualname__}")


def _malformed(what: str) -> ReplayError:
    return ReplayError(f"the grading record is malformed ({what}): this check cannot be graded")


def _decode_raw(obj: dict, dtypes) -> tuple[str, tuple[int, ...], bytes]:
    dtype, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
    if dtype not in dtypes:
        raise _malformed(f"dtype {dtype!r}")
    if (not isinstance(shape, list) or len(shape) > 32
            or not all(isinstance(n, int) and not isinstance(n, bool) and 0 <= n <= MAX_NUMBERS for n in shape)):
        raise _malformed(f"shape {shape!r}")
    if math.prod(shape) > MAX_NUMBERS or not isinstance(data, str):
        raise _malformed("an oversized value")
    try:
        raw = base64.b64decode(data, validate=True)
    except ValueError:
        raise _malformed("data that is not base64") from None
    return dtype, tuple(shape), raw


def _decode_tensor(obj: dict) -> torch.Tensor:
    dtype, shape, raw = _decode_raw(obj, TORCH_DTYPES)
    torch_dtype = TORCH_DTYPES[dtype]
    n = math.prod(shape)
    if len(raw) != n * torch.empty((), dtype=torch_dtype).element_size():
        raise _malformed(f"{len(raw)} bytes for a {dtype} tensor of shape {shape}")
    t = torch.empty(shape, dtype=torch_dtype) if n == 0 else \
        torch.frombuffer(bytearray(raw), dtype=torch_dtype).reshape(shape).clone()
    if obj.get("grad") is True and t.is_floating_point():
        t.requires_grad_(True)
    return t


def _decode_array(obj: dict) -> np.ndarray:
    dtype, shape, raw = _decode_raw(obj, NUMPY_DTYPES)
    np_dtype = np.dtype(dtype).newbyteorder("<")
    if len(raw) != math.prod(shape) * np_dtype.itemsize:
        raise _malformed(f"{len(raw)} bytes for a {dtype} array of shape {shape}")
    return np.frombuffer(raw, dtype=np_dtype).astype(np.dtype(dtype)).reshape(shape).copy()


def _arg_at(args: Any, path: Any) -> Any:
    if not isinstance(path, str):
        raise _malformed(f"argument path {path!r}")
    for p, leaf in _leaves(args):
        if p == path:
            return leaf
    raise _malformed(f"no argument at {path!r}")


def _load_module(m: torch.nn.Module, obj: dict) -> None:
    """Give ``m`` the recorded weights and train/eval modes (the same structure, or a malformed record)."""
    state, training = obj.get("state"), obj.get("training")
    if not isinstance(state, dict) or not isinstance(training, list):
        raise _malformed("a model without weights or modes")
    own = m.state_dict()
    if list(state) != list(own):
        raise _malformed("a model with other parameters")
    with torch.no_grad():
        for name, enc in state.items():
            value = _decode_tensor(enc) if isinstance(enc, dict) else None
            if value is None or value.shape != own[name].shape or value.dtype != own[name].dtype:
                raise _malformed(f"parameter {name}")
            own[name].copy_(value)
    modules = list(m.modules())
    if len(training) != len(modules) or not all(isinstance(x, bool) for x in training):
        raise _malformed("the modes of a model")
    for module, mode in zip(modules, training):
        module.training = mode


def _with_gradient(t: torch.Tensor, terms: list) -> torch.Tensor:
    """``t``'s value, with gradient ``J`` w.r.t. each ``x`` of ``terms``: ``t + J (x - x.detach())``."""
    total = t.detach().reshape(-1)
    for x, jac in terms:
        if jac.shape != (total.numel(), x.numel()):
            raise _malformed(f"a gradient of shape {tuple(jac.shape)}")
        total = total + jac.to(total.dtype) @ (x - x.detach()).reshape(-1).to(total.dtype)
    return total.reshape(t.shape)


def decode(obj: Any, args: Any = (), depth: int = 0, path: str = "", grads: dict | None = None) -> Any:
    """The value :func:`encode` recorded, rebuilt without running any recorded code.

    ``grads``: ``path -> [(argument, jacobian)]`` for the tensors of the result that depend on
    arguments with ``requires_grad`` (:func:`jacobians`), rebuilt with that gradient.
    """
    if depth > MAX_DEPTH or not isinstance(obj, dict):
        raise _malformed("a value that is not an object")
    kind = obj.get("t")
    if kind in ("NoneType", "bool", "int", "str"):
        v = obj.get("v")
        expected = {"NoneType": type(None), "bool": bool, "int": int, "str": str}[kind]
        if type(v) is not expected:
            raise _malformed(f"a {kind} holding {type(v).__name__}")
        return v
    if kind == "float":
        v = obj.get("v")
        if v in ("nan", "inf", "-inf"):
            return float(v)
        if type(v) not in (int, float):
            raise _malformed("a float holding no number")
        return float(v)
    if kind == "tensor":
        t = _decode_tensor(obj)
        terms = (grads or {}).get(path)
        return _with_gradient(t, terms) if terms else t
    if kind == "ndarray":
        return _decode_array(obj)
    if kind == "npscalar":
        a = _decode_array(obj)
        if a.shape != ():
            raise _malformed("a NumPy scalar with a shape")
        return a[()]
    if kind in ("list", "tuple"):
        items = obj.get("items")
        if not isinstance(items, list):
            raise _malformed(f"a {kind} without items")
        out = [decode(v, args, depth + 1, f"{path}/{i}", grads) for i, v in enumerate(items)]
        return out if kind == "list" else tuple(out)
    if kind == "dict":
        items = obj.get("items")
        if not isinstance(items, list) or not all(isinstance(i, list) and len(i) == 2 for i in items):
            raise _malformed("a dict without key-value pairs")
        out = {}
        for k, v in items:
            key = decode(k, args, depth + 1)
            try:
                out[key] = decode(v, args, depth + 1, f"{path}/{key!r}", grads)
            except TypeError:
                raise _malformed("a dict key that cannot be a key") from None
        return out
    if kind == "module":
        if "arg" in obj:
            return _arg_at(args, obj["arg"])
        like = _arg_at(args, obj.get("like"))
        if not isinstance(like, torch.nn.Module):
            raise _malformed("a model like an argument that is no model")
        import copy

        m = copy.deepcopy(like)
        _load_module(m, obj)
        return m
    raise _malformed(f"a value of kind {kind!r}")


def jacobians(result: Any, args: Any) -> list:
    """``[result path, argument path, jacobian or None]`` for every tensor of ``result`` that has a
    gradient w.r.t. an argument with ``requires_grad`` (the checkers of losses differentiate it)."""
    inputs = [(p, x) for p, x in _leaves(args) if isinstance(x, torch.Tensor) and x.requires_grad]
    out = []
    for path, y in _leaves(result) if inputs else ():
        if not (isinstance(y, torch.Tensor) and y.requires_grad and y.grad_fn is not None):
            continue
        if y.numel() * max(x.numel() for _, x in inputs) > MAX_JACOBIAN:
            raise Unrecordable("a result whose gradient is too large to record")
        rows: dict[str, list] = {p: [] for p, _ in inputs}
        flat = y.reshape(-1)
        try:
            for i in range(flat.numel()):
                gs = torch.autograd.grad(flat[i], [x for _, x in inputs], retain_graph=True, allow_unused=True)
                for (p, _), g in zip(inputs, gs):
                    rows[p].append(g)
        except RuntimeError:  # no usable graph: recorded without gradient, as the checker will find
            continue
        for p, x in inputs:
            if all(g is None for g in rows[p]):
                out.append([path, p, None])
                continue
            jac = torch.stack([torch.zeros(x.numel(), dtype=x.dtype) if g is None else g.reshape(-1) for g in rows[p]])
            out.append([path, p, _encode_tensor(jac.detach())])
    return out


def _gradients(grads: Any, args: Any) -> dict:
    """The recorded :func:`jacobians` as ``result path -> [(trusted argument, jacobian)]``."""
    if not isinstance(grads, list):
        raise _malformed("the gradients")
    out: dict[str, list] = {}
    for item in grads:
        if not isinstance(item, list) or len(item) != 3 or not isinstance(item[0], str):
            raise _malformed("a gradient")
        path, arg_path, jac = item
        x = _arg_at(args, arg_path)
        if not isinstance(x, torch.Tensor):
            raise _malformed("a gradient w.r.t. a value that is no tensor")
        if jac is not None:
            out.setdefault(path, []).append((x, _decode_tensor(jac) if isinstance(jac, dict) else None))
            if out[path][-1][1] is None:
                raise _malformed("a gradient")
    return out


def _changes(args: Any, before: dict[str, str]) -> list:
    """``[path, state]`` of every argument leaf the call changed (weights, modes, values in place)."""
    out = []
    for path, leaf in _leaves(args):
        if before.get(path) == digest(leaf):
            continue
        try:
            state = _encode_module(leaf) if isinstance(leaf, torch.nn.Module) else encode(leaf)
        except Unrecordable as err:
            raise Unrecordable(f"an argument changed into {err}") from None
        out.append([path, state])
    return out


def _apply_changes(args: Any, changes: Any) -> None:
    if not isinstance(changes, list):
        raise _malformed("the changes to the arguments")
    for item in changes:
        if not isinstance(item, list) or len(item) != 2:
            raise _malformed("a change to an argument")
        path, state = item
        leaf = _arg_at(args, path)
        if isinstance(leaf, torch.nn.Module):
            _load_module(leaf, state)
            continue
        value = decode(state)
        kind = torch.Tensor if isinstance(leaf, torch.Tensor) else np.ndarray
        if not isinstance(value, kind) or value.shape != leaf.shape or value.dtype != leaf.dtype:
            raise ReplayError("your function changed the shape or dtype of an argument it was given: work on a "
                              "copy (x.clone()) and return the result")
        if isinstance(leaf, torch.Tensor):
            with torch.no_grad():
                leaf.copy_(value)
        else:
            leaf[...] = value


# ----------------------------------------------------------------------------- the sandbox side


def _rng_state():
    return torch.get_rng_state(), np.random.get_state(), random.getstate()


def _set_rng_state(state) -> None:
    torch.set_rng_state(state[0])
    np.random.set_state(state[1])
    random.setstate(state[2])


def append_line(path: Path, entry: dict) -> None:
    """Append one JSON line to the record (refused past :data:`MAX_RECORD_BYTES`)."""
    line = json.dumps(entry, allow_nan=False, ensure_ascii=True) + "\n"
    try:
        size = os.path.getsize(path)
    except OSError:
        size = 0
    if size + len(line) > MAX_RECORD_BYTES:
        return
    with open(path, "a", encoding="ascii") as f:
        f.write(line)


class Recorder:
    """The student's ``fn``, recording each call the checker ``name`` makes of it to ``path``.

    The global random states (torch, NumPy, Python) are put back after each call, so that a
    function that draws random numbers does not shift the checker's later draws, which the
    replay, drawing nothing, could not follow.
    """

    def __init__(self, fn: Callable, name: str, path: Path):
        self.fn, self.name, self.path, self.calls = fn, name, Path(path), 0
        entry: dict = {"start": name}
        if not callable(fn):
            entry["not_callable"] = {"type": type(fn).__name__, "repr": repr(fn)[:200]}
        append_line(self.path, entry)

    def finish(self) -> None:
        append_line(self.path, {"end": self.name})

    def __call__(self, *args, **kwargs):
        call_args = (list(args), dict(kwargs))
        entry: dict = {"call": self.calls, "args": digest(call_args)}
        self.calls += 1
        before = {p: digest(leaf) for p, leaf in _leaves(call_args)}
        rng = _rng_state()
        try:
            result = self.fn(*args, **kwargs)
        except Exception as err:
            kind = ("NotImplementedError" if isinstance(err, NotImplementedError)
                    else "AssertionError" if isinstance(err, AssertionError) else "Exception")
            try:
                message = str(err)[:MAX_MESSAGE]
            except Exception:
                message = ""
            entry["raised"] = {"type": type(err).__name__[:100], "kind": kind, "message": message}
            raise
        except BaseException as err:  # KeyboardInterrupt: the cell's time limit; SystemExit
            entry["stopped"] = type(err).__name__[:100]
            raise
        else:
            try:
                entry["result"] = encode(result, call_args)
                grads = jacobians(result, call_args)
                if grads:
                    entry["grads"] = grads
            except Unrecordable as err:
                entry["unplain"] = str(err)
            except Exception as err:  # a tensor without plain storage (sparse, quantized, ...)
                entry["unplain"] = f"a value the grader could not record ({type(err).__name__}: {err})"[:MAX_MESSAGE]
            return result
        finally:
            _set_rng_state(rng)
            try:
                entry["after"] = _changes(call_args, before)
            except Exception as err:
                entry["unplain"] = str(err)[:MAX_MESSAGE]
            if len(json.dumps(entry)) > MAX_LINE_BYTES:
                entry = {"call": entry["call"], "args": entry["args"], "oversized": True}
            append_line(self.path, entry)


# ----------------------------------------------------------------------------- the trusted side


@dataclass
class Invocation:
    """One checker call as recorded: its calls of the student's function, and whether it finished."""

    name: str
    calls: list[dict] = field(default_factory=list)
    finished: bool = False
    not_callable: dict | None = None
    damaged: bool = False


@dataclass
class Section:
    """What the record holds for one cell: the checker calls made in it and the runner's events."""

    cell: str
    invocations: list[Invocation] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)

    def last(self, name: str) -> Invocation | None:
        """The last call of the checker ``name`` in this cell, or None."""
        found = [inv for inv in self.invocations if inv.name == name]
        return found[-1] if found else None


def parse(data: bytes) -> dict[str, Section]:
    """The record's sections by cell (``{"cell": ...}`` lines); a line that is not JSON damages
    the checker call it falls in. Raises ``ValueError`` for a record over the size limit."""
    if len(data) > MAX_RECORD_BYTES:
        raise ValueError(f"the grading record is larger than {MAX_RECORD_BYTES >> 20} MB")
    section = Section("")  # what comes before the first cell marker
    sections: dict[str, Section] = {"": section}
    current: Invocation | None = None
    for raw in data.split(b"\n"):
        if not raw.strip():
            continue
        try:
            entry = json.loads(raw)
            if not isinstance(entry, dict):
                raise ValueError
        except (ValueError, RecursionError):
            if current is not None:
                current.damaged = True
            continue
        if isinstance(entry.get("cell"), str) and "event" not in entry:
            section = sections.setdefault(entry["cell"], Section(entry["cell"]))
            current = None
        elif isinstance(entry.get("start"), str):
            current = Invocation(entry["start"], not_callable=entry.get("not_callable")
                                 if isinstance(entry.get("not_callable"), dict) else None)
            section.invocations.append(current)
        elif isinstance(entry.get("end"), str):
            if current is not None and current.name == entry["end"]:
                current.finished = True
            current = None
        elif "call" in entry:
            if current is not None:
                current.calls.append(entry)
        elif isinstance(entry.get("event"), str):
            target = sections.setdefault(entry["cell"], Section(entry["cell"])) \
                if isinstance(entry.get("cell"), str) else section
            target.events.append(entry)
    return sections


def _rebuild_exception(raised: Any) -> BaseException:
    if not isinstance(raised, dict) or not isinstance(raised.get("type"), str):
        raise _malformed("an exception")
    name, message = raised["type"], str(raised.get("message", ""))[:MAX_MESSAGE]
    base = {"NotImplementedError": NotImplementedError, "AssertionError": AssertionError}.get(
        raised.get("kind"), Exception)
    builtin = getattr(builtins, name, None)
    if isinstance(builtin, type) and issubclass(builtin, base) and name not in ("KeyError",):
        try:
            return builtin(message)
        except Exception:
            pass
    cls = type(name if name.isidentifier() else "Error", (base,), {"__str__": lambda self: message})
    return cls(message)


class Replay:
    """Stands in for the student's function in the trusted checker: returns what the record holds."""

    def __init__(self, invocation: Invocation):
        self.invocation, self.n = invocation, 0

    def __call__(self, *args, **kwargs):
        inv = self.invocation
        if self.n >= len(inv.calls):
            if inv.damaged:
                raise ReplayError("the grading record of this check is damaged (cut off?): it cannot be graded")
            if not inv.finished:
                raise ReplayError("not graded: the check did not finish in your notebook (time limit, memory limit "
                                  "or the kernel died; see the grading report)")
            raise ReplayError("the checker called your function more often than the record shows: was the checker "
                              "redefined or patched in your notebook?")
        call, self.n = inv.calls[self.n], self.n + 1
        call_args = (list(args), dict(kwargs))
        if call.get("args") != digest(call_args):
            raise ReplayError(f"your function was called with other inputs than the checker's (call {self.n}): was "
                              "the checker redefined or patched in your notebook?")
        if call.get("oversized"):
            raise ReplayError(f"what your function returned on call {self.n} is too large to record: the checker "
                              "expects a few numbers per input")
        if "unplain" in call:
            raise ReplayError(f"your function returned {call['unplain']}, which the grader cannot judge: {NOT_PLAIN}")
        if "stopped" in call:
            raise ReplayError(f"not graded: your function was stopped ({call['stopped']}) on call {self.n}: did it run "
                              "past the cell's time limit (a loop that never ends)?")
        _apply_changes(call_args, call.get("after", []))
        if "raised" in call:
            raise _rebuild_exception(call["raised"])
        if "result" not in call:
            raise _malformed("a call without a result")
        return decode(call["result"], call_args, grads=_gradients(call.get("grads", []), call_args))


@dataclass
class Verdict:
    """The trusted checker's verdict on one check: ``passed`` and the message the student reads."""

    passed: bool
    message: str


NOT_RUN = ("the checker was not run in your notebook: was it redefined, skipped, or its cell changed? Run the "
           "notebook from the top, with the checker cell as it was handed out")


def judge(checker, invocation: Invocation | None) -> Verdict:
    """Run the trusted ``checker`` on the recorded ``invocation`` (None: the checker was never called)."""
    if invocation is None:
        return Verdict(False, f"✗ {checker.title}: {NOT_RUN}.")
    if invocation.not_callable is not None:
        info = invocation.not_callable
        shown = str(info.get("repr", ""))[:200]
        fn = type(str(info.get("type", "object"))[:100] or "object", (), {"__repr__": lambda self: shown})()
    else:
        fn = Replay(invocation)
    out = io.StringIO()
    try:
        with redirect_stdout(out):
            checker.run(fn, strict=True)
    except AssertionError as err:
        return Verdict(False, str(err))
    except ReplayError as err:
        return Verdict(False, f"✗ {checker.title}: {err}")
    lines = [line for line in out.getvalue().splitlines() if line.strip()]
    return Verdict(True, lines[-1] if lines else f"✓ {checker.title}: all checks passed.")
