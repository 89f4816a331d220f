"""Where a run's messages go besides the bus: its recording and its live view.

``RunOutputs`` takes each message the twin records, hands it to every sink (a ``Recorder``, a
``FoxgloveLive``, or both) and adds the Foxglove channels derived from it (``twin.scene``), so a
recording and the live view always hold the same channels.
"""

from __future__ import annotations

import json
import time
from typing import Any, Mapping

import msgspec

from twin.recording import _dumps, _json_default
from twin.scene import SceneChannels


# the scene is large and made every step: the fast encoder, with the recorder's fallbacks (numpy)
_encode = msgspec.json.Encoder(enc_hook=_json_default).encode


class RunOutputs:
    """Fan-out of a run's messages to its sinks, with the scene channels derived on the way.

    Sinks need ``write_raw(topic, payload, log_time_ns, publish_time_ns)``; ``maybe_flush`` is
    passed to those that have it. With ``scene`` False nothing is derived; with ``truth`` the
    scene is drawn from the recorded truth (a camera measured the States), not the States.
    """

    def __init__(self, scenario, keys, sinks: list, scene: bool = True, truth: bool = False):
        self.sinks = [s for s in sinks if s is not None]
        self.scene = SceneChannels(scenario, keys) if scene else None
        # with a camera the twin records the plant's poses on truth: the scene shows those
        self._poses = keys.truth if truth else keys.state
        self._state = keys.state
        self._derived_from = {self._poses, keys.command, keys.events}

    def write_raw(self, topic: str, payload: bytes, log_time_ns: int | None = None,
                  publish_time_ns: int | None = None) -> None:  # fmt: skip
        t_ns = time.time_ns() if log_time_ns is None else int(log_time_ns)
        for sink in self.sinks:
            sink.write_raw(topic, payload, t_ns, publish_time_ns)
        if self.scene is not None and topic in self._derived_from:
            try:
                message = json.loads(payload)
            except ValueError:
                return
            if isinstance(message, dict):
                source = self._state if topic == self._poses else topic
                for derived_topic, derived in self.scene.derive(source, message, t_ns):
                    data = _encode(derived)
                    for sink in self.sinks:
                        sink.write_raw(derived_topic, data, t_ns)

    def write(self, topic: str, message: Mapping[str, Any], log_time_ns: int | None = None,
              publish_time_ns: int | None = None) -> None:  # fmt: skip
        self.write_raw(topic, _dumps(message).encode("utf-8"), log_time_ns, publish_time_ns)

    def maybe_flush(self) -> None:
        for sink in self.sinks:
            if hasattr(sink, "maybe_flush"):
                sink.maybe_flush()
