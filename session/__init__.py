"""The session server: the authoritative scene of each session, ordered durable ops, presence.

Layers, from the pure core outwards:
- :mod:`session.fields` (field readers and bounds), :mod:`session.state` (the scene value and
  its canonical encoding), :mod:`session.optype` (the op registry) and :mod:`session.optypes`
  (every op type, one record each), :mod:`session.ops` (validation) and :mod:`session.scene`
  (the pure ``apply(scene, op)`` and authorisation);
- :mod:`session.protocol` (frames, limits, the connection state table) and
  :mod:`session.store` (the op log interface, SQLite and in-memory backends);
- :mod:`session.room` (sequencer, group committer, fan-out), :mod:`session.connection`
  (bounded send queues);
- :mod:`session.service` (a server's shared state), :mod:`session.ws` (the WebSocket endpoint
  and heartbeat), :mod:`session.rest` (the HTTP API), :mod:`session.jobs` (job processes),
  :mod:`session.listener` (connection caps) and :mod:`session.server` (the aiohttp
  application, which packages above add routes to through the ``lattice.routes`` entry point).

The wire protocol is specified in docs/protocol.md; threats in session/THREAT_MODEL.md.
"""

from session.ops import OpRejected
from session.scene import EMPTY_SCENE, Scene, apply, encode_scene, scene_hash

__all__ = ["EMPTY_SCENE", "OpRejected", "Scene", "apply", "encode_scene", "scene_hash"]
