"""Actor handles: plain data (name, address, class path) that can be sent to other actors.

`h.method.remote(*a)` returns a `Future`; `h.method.tell(*a)` is fire-and-forget. Arguments are
checked against the method's signature here, in the caller, when the class is importable.
"""

from __future__ import annotations

import importlib
import inspect
import sys
from typing import Any

from fedhub.runtime import client as _client
from fedhub.runtime import codec

_class_cache: dict[str, Any] = {}
_sig_cache: dict[tuple[str, str], Any] = {}


def class_path(cls: type) -> str:
    """`module:qualname` of an actor class; the child process imports it by this path."""
    return f"{cls.__module__}:{cls.__qualname__}"


def resolve_class(path: str, *, imported_only: bool = False):
    """Import `module:qualname`; raises ImportError/AttributeError with the path in the message.
    `imported_only`: look only in modules this process has already imported (a path that came
    in a handle over the wire must not make a process import what the sender names)."""
    cls = _class_cache.get(path)
    if cls is None:
        module, _, qualname = path.partition(":")
        if imported_only:
            obj = sys.modules.get(module)
            if obj is None:
                raise ImportError(f"{module!r} is not imported in this process")
        else:
            obj = importlib.import_module(module)
        for part in qualname.split("."):
            obj = getattr(obj, part)
        cls = _class_cache[path] = obj
    return cls


def _method_sig(path: str, method: str):
    """The method's signature without `self`, or None when the class is not importable here."""
    key = (path, method)
    try:
        return _sig_cache[key]
    except KeyError:
        pass
    try:
        cls = resolve_class(path, imported_only=True)  # the actor classes are imported by now
    except Exception:
        sig = None
    else:
        fn = inspect.getattr_static(cls, method, None)
        if fn is None or method.startswith("_"):
            raise AttributeError(
                f"actor class {cls.__qualname__} has no public method {method!r}"
            ) from None
        if isinstance(fn, (staticmethod, classmethod)):
            sig = inspect.signature(getattr(cls, method))
        elif callable(fn):
            sig = inspect.signature(fn)
            params = list(sig.parameters.values())[1:]  # drop self
            sig = sig.replace(parameters=params)
        else:
            raise AttributeError(f"{cls.__qualname__}.{method} is not a method")
    _sig_cache[key] = sig
    return sig


_arity_cache: dict[int, tuple[int, int] | None] = {}


def _fast_arity(sig) -> tuple[int, int] | None:
    """(min, max) positional count when the signature has only positional-or-keyword or
    positional-only parameters and *args; None otherwise (then Signature.bind decides)."""
    key = id(sig)
    if key not in _arity_cache:
        lo, hi, ok = 0, 0, True
        for p in sig.parameters.values():
            if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD):
                hi += 1
                lo += p.default is p.empty
            elif p.kind == p.VAR_POSITIONAL:
                hi = 1 << 30
            elif p.kind == p.KEYWORD_ONLY and p.default is p.empty:
                ok = False
        _arity_cache[key] = (lo, hi) if ok else None
    return _arity_cache[key]


class ActorMethod:
    """`handle.method`: call it with `.remote(...)` (a Future) or `.tell(...)` (no reply)."""

    __slots__ = ("_handle", "_name", "_sig", "_arity")

    def __init__(self, handle: ActorHandle, name: str):
        self._handle = handle
        self._name = name
        self._sig = sig = _method_sig(handle.cls, name)
        # Positional counts accepted without Signature.bind (None: always bind).
        self._arity = (0, 1 << 62) if sig is None else _fast_arity(sig)

    def _check(self, args, kwargs) -> None:
        sig = self._sig
        if sig is not None:
            fast = _fast_arity(sig)
            if fast is not None and not kwargs and fast[0] <= len(args) <= fast[1]:
                return  # the common case, without the cost of Signature.bind
            try:
                self._sig.bind(*args, **kwargs)
            except TypeError as exc:
                raise TypeError(
                    f"{self._handle.name}.{self._name}.remote(): {exc}"
                ) from None

    def remote(self, *args, **kwargs):
        """Send the call; returns a `Future` (use `rt.get(fut, timeout=...)`)."""
        arity = self._arity
        if kwargs or arity is None or not arity[0] <= len(args) <= arity[1]:
            self._check(args, kwargs)
        return _dispatch(self._handle, self._name, args, kwargs, True)

    def tell(self, *args, **kwargs) -> None:
        """Send the call without waiting for or receiving a result (errors are logged remotely)."""
        self._check(args, kwargs)
        _dispatch(self._handle, self._name, args, kwargs, False)

    def __call__(self, *args, **kwargs):
        raise TypeError(
            f"actor methods cannot be called directly: use "
            f"{self._handle.name}.{self._name}.remote(...) for a future, or .tell(...)"
        )

    def __repr__(self) -> str:
        return f"<ActorMethod {self._handle.name}.{self._name}>"


class ActorHandle:
    """Reference to an actor: `name`, `address` (endpoint string) and `cls` (import path)."""

    # `__dict__` caches the ActorMethods: `h.ping` is then found by plain attribute lookup,
    # without the failed lookup (an AttributeError raised and caught) before __getattr__.
    __slots__ = ("name", "address", "cls", "incarnation", "__dict__")

    def __init__(self, name: str, address: str, cls: str, incarnation: int = 0):
        self.name = name
        self.address = address
        self.cls = cls
        # The newest incarnation the creator knew of: calls carry it, so an actor that was
        # restarted refuses calls meant for the previous (dead) incarnation.
        self.incarnation = incarnation

    def __getattr__(self, method: str) -> ActorMethod:
        """Only reached on a method's first use on this handle (then it is in `__dict__`)."""
        if method.startswith("_"):
            raise AttributeError(method)
        m = self.__dict__[method] = ActorMethod(self, method)
        return m

    def to_wire(self) -> list:
        return [self.name, self.address, self.cls, _client.known_incarnation(self)]

    @classmethod
    def from_wire(cls, data) -> ActorHandle:
        if not (isinstance(data, list) and len(data) == 4 and all(isinstance(x, str) for x in
                data[:3]) and isinstance(data[3], int)):
            raise codec.CodecError(f"bad actor handle record {data!r}")
        return cls(*data)

    def __eq__(self, other) -> bool:
        return isinstance(other, ActorHandle) and (self.name, self.address, self.cls) == (
            other.name, other.address, other.cls)

    def __hash__(self) -> int:
        return hash((self.name, self.address))

    def __repr__(self) -> str:
        return f"ActorHandle(name={self.name!r}, address={self.address!r})"

    def __reduce__(self):
        return (ActorHandle, (self.name, self.address, self.cls, self.incarnation))


codec.register_handle(ActorHandle, ActorHandle.from_wire)


def _dispatch(handle: ActorHandle, method: str, args, kwargs, reply: bool):
    addr = handle.address
    if addr.startswith("local://"):
        return _client.call_local(handle, method, args, kwargs, reply)
    return _client.get_client().call(handle, method, args, kwargs, reply)
