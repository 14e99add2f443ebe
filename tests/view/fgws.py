"""
A Foxglove WebSocket client for the tests: it speaks the SDK's subprotocol (``foxglove.sdk.v1``,
Foxglove's ws-protocol v1) as the Foxglove app does, with the ``websockets`` package.

It reads ``serverInfo`` and ``advertise``, subscribes to channels by topic, and decodes
``messageData`` frames (opcode 0x01: uint32 subscription id, uint64 log time [ns], payload, little
endian): protobuf payloads with the message class built from the advertised schema (a
``FileDescriptorSet``, base64), JSON payloads with ``json``.  ``time`` frames (opcode 0x02) are kept.
A background thread receives; :meth:`wait` polls what arrived.
"""

from __future__ import annotations

import base64
import json
import struct
import threading
import time
from dataclasses import dataclass

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from websockets.sync.client import connect

SUBPROTOCOL = 'foxglove.sdk.v1'
_MESSAGE_DATA, _TIME = 0x01, 0x02


@dataclass
class Received:
    topic: str
    log_time_ns: int
    message: object          # a protobuf message or a decoded JSON value


def protobuf_class(schema_name: str, schema_b64: str) -> type:
    """The message class of ``schema_name`` from an advertised protobuf schema (base64 FileDescriptorSet)."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


class FoxgloveClient:
    """Connect to ``url`` (``ws://host:port``); a context manager that closes the connection."""

    def __init__(self, url: str, timeout_s: float = 10.0) -> None:
        self._connection = connect(url, subprotocols=[SUBPROTOCOL], open_timeout=timeout_s, max_size=None)
        self.ws = self._connection.__enter__()
        self.subprotocol = self.ws.subprotocol
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}           # channel id -> advertisement
        self.received: list[Received] = []
        self.times: list[int] = []
        self.errors: list[str] = []
        self._subs: dict[int, dict] = {}               # subscription id -> channel
        self._decoders: dict[int, object] = {}
        self._lock = threading.RLock()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def __enter__(self) -> 'FoxgloveClient':
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._connection.__exit__(None, None, None)
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        try:
            for frame in self.ws:
                self._handle(frame)
        except Exception as err:  # noqa: BLE001  (closed connection, or a decoding failure: reported)
            if type(err).__name__ not in ('ConnectionClosedOK', 'ConnectionClosedError'):
                self.errors.append(f'{type(err).__name__}: {err}')

    def _handle(self, frame: str | bytes) -> None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            with self._lock:
                if msg['op'] == 'serverInfo':
                    self.server_info = msg
                elif msg['op'] == 'advertise':
                    for ch in msg['channels']:
                        self.channels[ch['id']] = ch
            return
        if frame[0] == _TIME:
            self.times.append(struct.unpack_from('<Q', frame, 1)[0])
            return
        if frame[0] != _MESSAGE_DATA:
            return
        sub_id, log_time = struct.unpack_from('<IQ', frame, 1)
        payload = bytes(frame[13:])
        ch = self._subs[sub_id]
        decoded = (json.loads(payload) if ch['encoding'] == 'json'
                   else self._decoders[sub_id].FromString(payload))
        with self._lock:
            self.received.append(Received(ch['topic'], log_time, decoded))

    def wait(self, condition, timeout_s: float) -> bool:
        """Poll ``condition()`` (under the client's lock) until true or ``timeout_s`` passes."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if condition():
                    return True
            time.sleep(0.02)
        with self._lock:
            return condition()

    def topics(self) -> dict[str, dict]:
        with self._lock:
            return {ch['topic']: ch for ch in self.channels.values()}

    def subscribe(self, topics: list[str]) -> None:
        """Subscribe to the advertised channels of ``topics`` (one subscription id each)."""
        by_topic = self.topics()
        subs = []
        for topic in topics:
            ch = by_topic[topic]
            sub_id = len(self._subs) + 1
            if ch['encoding'] == 'protobuf':
                self._decoders[sub_id] = protobuf_class(ch['schemaName'], ch['schema'])
            self._subs[sub_id] = ch
            subs.append({'id': sub_id, 'channelId': ch['id']})
        self.ws.send(json.dumps({'op': 'subscribe', 'subscriptions': subs}))

    def messages(self, topic: str) -> list[Received]:
        with self._lock:
            return [r for r in self.received if r.topic == topic]
