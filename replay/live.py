"""Live replay: a session whose participants watch a recording together.

A *replay session* is an ordinary session whose metadata names a recording
(``meta.replay = sha256`` of the .lrec bytes, which the server keeps in ``DATA/replays/``). Its
own scene holds the audience (participants, chat) and one thing more: its shared playback
timeline is the replay's transport. So the host's controls are the ordinary ``playback.play``,
``playback.pause``, ``playback.seek`` and ``playback.rate`` ops, sequenced and logged like any
other; and every viewer computes the same recording position from the same committed playback
state and the server clock (docs/protocol.md §6.4, §13):

    position(t) = session.playback.raw_position(t), clamped to [0, duration]
                  (wrapped modulo duration when the play op set loop)

Each viewer then shows the recording at that position with its own
:class:`replay.player.Player` (:class:`ReplayFollower` couples one to a connected
:class:`clients.client.SessionClient`), so the recorded scene never travels over the session's
WebSocket, and a seek costs one op whatever its distance.

:func:`open_replay` creates a replay session on a running server (``POST /api/replays`` and
``lattice replay talk.lrec --serve`` call it).
"""

from __future__ import annotations

import asyncio
import hashlib
import secrets
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from replay.format import Recording, RecordingError
from replay.player import Player, transport_position, verify
from session.ops import read_id
from session.scene import Playback

if TYPE_CHECKING:
    from clients.client import SessionClient
    from session.server import SessionServer

REPLAYS_DIR = "replays"  # under the server's data dir: <sha256>.lrec


@dataclass(frozen=True, slots=True)
class ReplayInfo:
    """A replay session made by :func:`open_replay`."""

    session: str
    replay: str  # sha256 of the recording's bytes
    source: str  # id of the recorded session
    duration: float
    ops: int
    damage: str | None  # where the recording stops early, if it does

    def to_json(self) -> dict:
        return {
            "session": self.session,
            "replay": self.replay,
            "source": self.source,
            "duration": self.duration,
            "ops": self.ops,
            "damage": self.damage,
        }


def replay_name(sha256: str) -> str:
    """The name a server keeps the recording with this content hash under (its blob store:
    ``DATA/replays/<sha256>.lrec``, or Redis)."""
    return f"{sha256}.lrec"


def _check(data: bytes) -> Recording:
    recording = Recording.from_bytes(data)
    verify(recording)  # a recording whose ops do not replay would fail every viewer later
    return recording


async def open_replay(
    server: SessionServer,
    data: bytes,
    *,
    session: str | None = None,
    name: str | None = None,
    autoplay: bool = False,
) -> ReplayInfo:
    """Make a replay session of a recording on a running server.

    The recording is checked (every record replayed, every keyframe matched), stored by its
    sha256 in ``DATA/replays/``, and its models are added to the server's model store (viewers
    fetch them like any model). The new session starts paused at position 0, or playing with
    ``autoplay``.

    Args:
        server: the running server's state (``RunningServer.server``).
        data: the .lrec bytes (untrusted). A damaged recording is accepted and plays up to its
            damage (:attr:`ReplayInfo.damage` says where).
        session: id of the new session (random if None).
        name: its display name (default: "Replay of <recorded session's name or id>").

    Raises:
        RecordingError if the recording is unusable or its ops do not replay; ModelError if an
        embedded model is not a valid .lat file; SessionExists; OpRejected for a bad id.
    """
    session = read_id(session, "session") if session is not None else "s-" + secrets.token_hex(4)
    recording = await asyncio.to_thread(_check, data)
    digest = hashlib.sha256(data).hexdigest()
    for lat in recording.models.values():  # readable by the replay session's audience
        await server.store_lat(lat, session)
    await server.put_blob(REPLAYS_DIR, replay_name(digest), data)
    header = recording.header
    label = header.meta.get("name") or header.session
    info = await server.create_session(
        session,
        name=str(name if name is not None else f"Replay of {label}")[:200],
        replay=digest,
        replay_of=header.session,
        duration=recording.duration,
    )
    if autoplay:
        room = await server.room(info.session)
        await room.wait_committed(room.submit_system({"type": "playback.play"}))
    return ReplayInfo(
        session=info.session,
        replay=digest,
        source=header.session,
        duration=recording.duration,
        ops=recording.n_ops,
        damage=None if recording.damage is None else str(recording.damage),
    )


def replay_position(playback: Playback, server_time: float, duration: float) -> float:
    """The recording position (s) a replay session's playback shows at ``server_time``."""
    return transport_position(playback, server_time, duration)


class _SessionTime:
    """The session's server clock as the follower's client estimates it."""

    def __init__(self, client: SessionClient) -> None:
        self._client = client

    def now(self) -> float:
        return self._client.server_now()


class ReplayFollower:
    """Keep a :class:`Player` at the moment a replay session shows.

    The player's transport is the session's committed playback (refreshed on every playback op
    and snapshot the client mirrors), read against the client's estimate of server time.
    :meth:`run` (or the caller, with :meth:`update`) moves the scene on time. The control
    methods send the ordinary playback ops, so they need a role that may send them (host,
    presenter or bot).

    Args:
        client: a connected SessionClient of the replay session.
        recording: the session's recording (:meth:`open` downloads it).
    """

    def __init__(self, client: SessionClient, recording: Recording) -> None:
        self.client = client
        self.recording = recording
        self.player = Player(recording, clock=_SessionTime(client))
        self._closed = False
        client.on("op", self._on_op)
        client.on("snapshot", self._on_snapshot)
        self.player.follow(client.scene.playback)

    @classmethod
    async def open(cls, client: SessionClient) -> ReplayFollower:
        """Download the recording of the client's (connected) replay session and follow it.

        Raises RecordingError if the session is not a replay session or the download does not
        match its sha256."""
        state = await client.server_state()
        meta: dict[str, Any] = state.get("meta") or {}
        digest = meta.get("replay")
        if not isinstance(digest, str):
            raise RecordingError(f"session {client.session!r} is not a replay session")
        data = await client.download(f"/api/replays/{digest}")
        if hashlib.sha256(data).hexdigest() != digest:
            raise RecordingError(f"the recording downloaded for {digest} has other content")
        recording = await asyncio.to_thread(Recording.from_bytes, data)
        return cls(client, recording)

    def _on_op(self, record: dict, scene: Any) -> None:
        if record["type"].startswith("playback."):
            self.player.follow(scene.playback)

    def _on_snapshot(self, scene: Any) -> None:
        self.player.follow(scene.playback)

    def position(self) -> float:
        return self.player.position()

    def update(self):
        """Bring the player to the shared position now; returns its scene."""
        return self.player.update()

    async def run(self) -> None:
        """Keep the player on time until cancelled."""
        await self.player.run()

    def close(self) -> None:
        """Stop following (the client stays connected)."""
        if not self._closed:
            self._closed = True
            self.client.off("op", self._on_op)
            self.client.off("snapshot", self._on_snapshot)

    # -- host controls: ordinary ops ------------------------------------------------------------
    async def play(self, *, loop: bool | None = None) -> int:
        op: dict[str, Any] = {"type": "playback.play"}
        if loop is not None:
            op["loop"] = loop
        return await self.client.submit(op)

    async def pause(self) -> int:
        return await self.client.submit({"type": "playback.pause"})

    async def seek(self, position: float) -> int:
        return await self.client.submit({"type": "playback.seek", "position": position})

    async def set_rate(self, rate: float) -> int:
        return await self.client.submit({"type": "playback.rate", "rate": rate})
