"""A minimal Foxglove WebSocket client for the tests, on the `websockets` package: connect,
read the advertised channels, subscribe, decode messages.

It offers the subprotocols foxglove.websocket.v1 and foxglove.sdk.v1: foxglove-sdk's server
(0.30) accepts only the latter, the same protocol (messages and framing) under its new name.
"""

from __future__ import annotations

import json
import struct
import time
from typing import Any

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
OP_MESSAGE_DATA = 0x01
DEBUG = False


def connect_when_up(url: str, deadline: float) -> Any:
    """Connect to `url` (retrying until the server is up, or `deadline` on the monotonic
    clock)."""
    from websockets.sync.client import connect

    while True:
        try:
            return connect(url, subprotocols=SUBPROTOCOLS, open_timeout=2)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)  # polling for the server's port, with a deadline


def collect(ws: Any, topics: set[str], deadline: float,
            done: Any = None) -> tuple[dict[str, dict[str, Any]], dict[str, list[Any]]]:
    """Subscribe to `topics` as they are advertised; gather decoded JSON messages per topic
    until done(messages) is true, the server closes, or `deadline`. Returns (advertised
    channels by topic, messages by topic); each message is (log_time_ns, decoded JSON)."""
    from websockets.exceptions import ConnectionClosed

    channels: dict[str, dict[str, Any]] = {}
    subs: dict[int, str] = {}
    msgs: dict[str, list[Any]] = {t: [] for t in topics}
    next_id = 1
    while time.monotonic() < deadline:
        if done is not None and done(msgs):
            break
        try:
            frame = ws.recv(timeout=max(0.05, min(1.0, deadline - time.monotonic())))
        except TimeoutError:
            continue
        except ConnectionClosed:  # the server is gone (a replay that ended)
            break
        if isinstance(frame, str):
            msg = json.loads(frame)
            if DEBUG:
                print("text", frame[:300])
            if msg.get("op") == "advertise":
                new = []
                for ch in msg["channels"]:
                    channels[ch["topic"]] = ch
                    if ch["topic"] in topics and ch["topic"] not in subs.values():
                        new.append({"id": next_id, "channelId": ch["id"]})
                        subs[next_id] = ch["topic"]
                        next_id += 1
                if new:
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
            continue
        if frame[0] == OP_MESSAGE_DATA:
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            topic = subs.get(sub_id)
            if topic is not None:
                msgs[topic].append((log_time, json.loads(frame[13:])))
    return channels, msgs
