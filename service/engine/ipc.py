"""Frames between the service process and its engine core process: msgpack messages over a Unix socket.

Each frame is a 4-byte big-endian length and a msgpack array; arrays and tensors travel as safetensors
bytes and errors as (type name, message, retry-after). msgpack rather than pickle: nothing that arrives
can run code (and ``multiprocessing``'s queues and pipes pickle, so the socket is spoken directly).
"""

from __future__ import annotations

import socket
import struct
import threading
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
from safetensors.numpy import load as load_arrays
from safetensors.numpy import save as save_arrays
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors

from drivepi.model.preprocess import SceneBatch

from . import errors

HEADER = struct.Struct(">I")
TOKEN, END, ERROR = 0, 1, 2  # kinds of a step frame's events


class ChannelClosed(ConnectionError):
    """The other process closed its end (or died)."""


class Channel:
    """One end of the socket: ``send`` from any thread (a lock keeps frames whole), ``receive`` from one."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self._write = threading.Lock()

    def send(self, message: list) -> None:
        self.send_built(lambda: message)

    def send_built(self, build: Callable[[], list]) -> None:
        """Send what ``build`` returns, built while no other frame can be written: a snapshot taken in it is
        ordered with every other frame as the state it reads was (a reply sent before it shows in it)."""
        try:
            with self._write:
                payload = msgpack.packb(build(), use_bin_type=True)
                self.sock.sendall(HEADER.pack(len(payload)))
                self.sock.sendall(payload)
        except OSError as exc:
            raise ChannelClosed(str(exc)) from exc

    def receive(self) -> list | None:
        """The next message, or None once the other end has closed."""
        header = self._read(HEADER.size)
        if header is None:
            return None
        payload = self._read(HEADER.unpack(header)[0])
        if payload is None:
            return None
        return msgpack.unpackb(payload, raw=False, use_list=True)

    def _read(self, size: int) -> bytes | None:
        buffer = bytearray(size)
        view, done = memoryview(buffer), 0
        while done < size:
            try:
                count = self.sock.recv_into(view[done:])
            except OSError:
                return None
            if count == 0:
                return None
            done += count
        return bytes(buffer)

    def close(self) -> None:
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()


def pack_batch(batch: SceneBatch) -> bytes:
    return save_tensors({name: getattr(batch, name).contiguous() for name in SceneBatch.__dataclass_fields__})


def unpack_batch(blob: bytes) -> SceneBatch:
    return SceneBatch(**load_tensors(blob))


def pack_arrays(**arrays: np.ndarray) -> bytes:
    return save_arrays({name: np.ascontiguousarray(array) for name, array in arrays.items()})


def unpack_arrays(blob: bytes) -> dict[str, np.ndarray]:
    return load_arrays(blob)


# The errors a caller may meet, by name: what the engine raises at admission or in a batch, and bad arguments.
_ERRORS: dict[str, type[BaseException]] = {
    cls.__name__: cls for cls in (errors.EngineError, errors.Overloaded, errors.Draining, errors.DeadlineExceeded,
                                  errors.Cancelled, errors.SceneNotFound, errors.BatchFailed, ValueError)
}


def pack_error(error: BaseException) -> list[Any]:
    name = type(error).__name__ if type(error).__name__ in _ERRORS else "EngineError"
    return [name, str(error), getattr(error, "retry_after", None)]


def unpack_error(name: str, message: str, retry_after: float | None) -> BaseException:
    cls = _ERRORS.get(name, errors.EngineError)
    if cls is errors.Overloaded:
        return errors.Overloaded(message, retry_after if retry_after is not None else 1.0)
    return cls(message)
