"""Op types about the people in a session: chat, roles, kicks, and the server's own joins and
leaves."""

from __future__ import annotations

from collections.abc import Mapping

from session.fields import (
    MAX_NAME_LEN,
    MAX_TEXT_LEN,
    OpRejected,
    field_of,
    read_id,
    read_role,
    read_text,
)
from session.optype import ALL_ROLES, HOST_ROLES, SERVER_ONLY, OpType
from session.state import ChatMessage, Participant, Scene, replace

CHAT_KEEP = 200  # the scene keeps the newest messages; the op log keeps all of them
MAX_PARTICIPANTS = 10_000


def _chat_schema(op: Mapping, stamped: bool) -> dict:
    return {"text": read_text(field_of(op, "text"), "text", MAX_TEXT_LEN, allow_empty=False)}


def _chat_post(scene: Scene, op: Mapping) -> Scene:
    chat = (*scene.chat[-(CHAT_KEEP - 1) :], ChatMessage(op["by"], op["text"], op["ts"]))
    return replace(scene, chat=chat, chat_total=scene.chat_total + 1)


def _participant(scene: Scene, pid: str) -> Participant:
    person = scene.participants.get(pid)
    if person is None:
        raise OpRejected("not_found", f"participant={pid!r} has never joined this session")
    return person


def _with_participant(scene: Scene, pid: str, person: Participant) -> Scene:
    participants = dict(scene.participants)
    participants[pid] = person
    return replace(scene, participants=participants)


def _participant_only(op: Mapping, stamped: bool) -> dict:
    return {"participant": read_id(field_of(op, "participant"), "participant")}


def _grant_schema(op: Mapping, stamped: bool) -> dict:
    return {
        "participant": read_id(field_of(op, "participant"), "participant"),
        "role": read_role(field_of(op, "role")),
    }


def _grant(scene: Scene, op: Mapping) -> Scene:
    person = _participant(scene, op["participant"])
    return _with_participant(
        scene, op["participant"], Participant(person.name, op["role"], person.online, False)
    )


def _revoke(scene: Scene, op: Mapping) -> Scene:
    person = _participant(scene, op["participant"])
    return _with_participant(
        scene, op["participant"], Participant(person.name, "viewer", person.online, person.kicked)
    )


def _kick(scene: Scene, op: Mapping) -> Scene:
    person = _participant(scene, op["participant"])
    return _with_participant(
        scene, op["participant"], Participant(person.name, person.role, False, True)
    )


def _join_schema(op: Mapping, stamped: bool) -> dict:
    return {
        "participant": read_id(field_of(op, "participant"), "participant"),
        "name": read_text(field_of(op, "name"), "name", MAX_NAME_LEN),
        "role": read_role(field_of(op, "role")),
    }


def _join(scene: Scene, op: Mapping) -> Scene:
    pid = op["participant"]
    person = scene.participants.get(pid)
    if person is None:
        if len(scene.participants) >= MAX_PARTICIPANTS:
            raise OpRejected("limit", f"the session already has {MAX_PARTICIPANTS} participants")
        person = Participant(op["name"], op["role"], True, False)
    elif person.kicked:
        raise OpRejected("forbidden", f"participant={pid!r} was kicked from this session")
    else:
        # A returning participant keeps the role the scene gave them (grants outlive tokens).
        person = Participant(op["name"], person.role, True, False)
    return _with_participant(scene, pid, person)


def _leave(scene: Scene, op: Mapping) -> Scene:
    person = _participant(scene, op["participant"])
    return _with_participant(
        scene, op["participant"], Participant(person.name, person.role, False, person.kicked)
    )


OP_TYPES = (
    OpType("chat.post", ("text",), _chat_schema, _chat_post, ALL_ROLES),
    OpType(
        "role.grant", ("participant", "role"), _grant_schema, _grant, HOST_ROLES, not_on_self=True
    ),
    OpType(
        "role.revoke", ("participant",), _participant_only, _revoke, HOST_ROLES, not_on_self=True
    ),
    OpType(
        "participant.kick",
        ("participant",),
        _participant_only,
        _kick,
        HOST_ROLES,
        not_on_self=True,
        evicts=True,
    ),
    OpType("participant.join", ("participant", "name", "role"), _join_schema, _join, SERVER_ONLY),
    OpType("participant.leave", ("participant",), _participant_only, _leave, SERVER_ONLY),
)
