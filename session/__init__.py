"""The session server: the authoritative scene of each session, ordered durable ops, presence.

Layers, from the pure core outwards:
- :mod:`session.ops` (op schemas, roles) and :mod:`session.scene` (the scene value, the pure
  ``apply(scene, op)``, the canonical encoding and hash);
- :mod:`session.protocol` (frames, limits, the connection state table) and
  :mod:`session.store` (the op log interface, SQLite and in-memory backends);
- :mod:`session.room` (sequencer, group committer, fan-out), :mod:`session.connection`
  (bounded send queues) and :mod:`session.server` (the aiohttp application).

The wire protocol is specified in docs/protocol.md; threats in session/THREAT_MODEL.md.
"""

from session.ops import OpRejected
from session.scene import EMPTY_SCENE, Scene, apply, encode_scene, scene_hash

__all__ = ["EMPTY_SCENE", "OpRejected", "Scene", "apply", "encode_scene", "scene_hash"]
