"""HMAC-signed join tokens and the server's signing secret.

A token is ``base64url(payload) "." base64url(HMAC-SHA256(secret, payload))`` where the payload
is compact JSON with sorted keys:

    {"exp": unix s, "iat": unix s, "n": participant name, "p": participant id,
     "r": role, "s": session id (or "*" for an admin token), "v": 1}

plus ``"m": true`` in a reusable token (absent otherwise): a link for any number of people,
each page that opens it a participant of its own (:meth:`Claims.join_identity`). An empty
``n`` leaves the name to the joining client (its hello's ``name``).

The secret is 32 random bytes stored hex-encoded in ``DATA/secret.key``, created on first use
with mode 0600; a key file readable by group or others is refused. Verification is constant
time; every failure raises :class:`AuthError` with a code (``bad_token``, ``forged``,
``expired``, ``wrong_session``, ``forbidden``).
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import json
import os
import secrets
import stat
from dataclasses import dataclass
from pathlib import Path

from session.clock import Clock, MonotonicClock
from session.fields import MAX_NAME_LEN, read_text
from session.ops import ROLES, OpRejected, read_id

TOKEN_VERSION = 1
MAX_TOKEN_LEN = 2048
DEFAULT_TTL = 8 * 3600.0  # one conference day; a token is rechecked on every (re)join
ADMIN_SESSION = "*"
SECRET_FILE = "secret.key"


class AuthError(Exception):
    """A token is malformed, forged, expired or not valid for what it is used for."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


@dataclass(frozen=True, slots=True)
class Claims:
    session: str
    role: str
    participant: str
    name: str
    expires: float
    issued: float
    reusable: bool = False

    @property
    def is_admin(self) -> bool:
        return self.session == ADMIN_SESSION

    def join_identity(self, name: object, guest: object, client: str) -> tuple[str, str]:
        """The participant id and display name a hello with this token joins as.

        A token names one participant; a reusable one is a prefix, and each ``guest`` key (a
        secret the page keeps and never shows; the hello's ``client`` id when it sends none)
        becomes a participant of its own: ``<prefix>.<12 hex of sha256(guest)>``. The name is
        the token's, else the hello's ``name``, else ``<role>-<last 4 of the id>``.

        Accepts untrusted hello fields; raises OpRejected naming the field.
        """
        given = "" if name is None else read_text(name, "name", MAX_NAME_LEN).strip()
        participant = self.participant
        if self.reusable:
            key = client if guest is None else read_id(guest, "guest")
            digest = hashlib.sha256(key.encode()).hexdigest()[:12]
            participant = f"{participant[:51]}.{digest}"
        return participant, self.name or given or f"{self.role}-{participant[-4:]}"


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode("ascii")


def _unb64(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


class TokenSigner:
    """Mints and verifies tokens with one secret.

    Args:
        secret: at least 16 bytes.
        clock: time source for ``iat`` and expiry checks (server time, seconds).
    """

    def __init__(self, secret: bytes, clock: Clock | None = None) -> None:
        if len(secret) < 16:
            raise ValueError(f"secret has {len(secret)} bytes; at least 16 are needed")
        self._secret = secret
        self._clock = clock or MonotonicClock()

    def _sign(self, payload: bytes) -> bytes:
        return hmac.new(self._secret, payload, hashlib.sha256).digest()

    def mint(
        self,
        session: str,
        role: str,
        *,
        participant: str | None = None,
        name: str = "",
        ttl: float = DEFAULT_TTL,
        reusable: bool = False,
    ) -> str:
        """A token for ``session`` (or ADMIN_SESSION) and ``role``, valid for ``ttl`` seconds.

        ``participant`` defaults to a fresh random id, so every token is a new participant
        unless the caller reuses an id (e.g. to rejoin as the same person with a new token).
        ``reusable``: every page that joins with it is a new participant (its id prefixed with
        ``participant``). Without a ``name`` the joining client names itself.
        """
        if role not in ROLES:
            raise ValueError(f"role={role!r} is not one of {', '.join(ROLES)}")
        if session != ADMIN_SESSION:
            read_id(session, "session")
        if ttl <= 0:
            raise ValueError(f"ttl={ttl} must be positive")
        participant = participant or "p-" + secrets.token_hex(6)
        read_id(participant, "participant")
        now = self._clock.now()
        claims: dict = {
            "exp": round(now + ttl, 3),
            "iat": round(now, 3),
            "n": name,
            "p": participant,
            "r": role,
            "s": session,
            "v": TOKEN_VERSION,
        }
        if reusable:
            claims["m"] = True
        payload = json.dumps(claims, separators=(",", ":"), sort_keys=True).encode()
        return _b64(payload) + "." + _b64(self._sign(payload))

    def verify(self, token: object, *, session: str | None = None) -> Claims:
        """Check a token's signature and expiry (and session, when given); return its claims.

        Accepts untrusted input. Raises AuthError.
        """
        if not isinstance(token, str) or not 0 < len(token) <= MAX_TOKEN_LEN:
            raise AuthError("bad_token", "token must be a non-empty string of at most 2048 chars")
        body, dot, signature = token.partition(".")
        if not dot:
            raise AuthError("bad_token", "token has no signature part")
        try:
            payload = _unb64(body)
            mac = _unb64(signature)
        except (binascii.Error, ValueError) as exc:
            raise AuthError("bad_token", f"token is not base64url: {exc}") from exc
        if not hmac.compare_digest(mac, self._sign(payload)):
            raise AuthError("forged", "token signature does not match this server's secret")
        try:
            data = json.loads(payload)
            claims = Claims(
                session=data["s"],
                role=data["r"],
                participant=data["p"],
                name=data["n"],
                expires=float(data["exp"]),
                issued=float(data["iat"]),
                reusable=data.get("m", False),
            )
            version = data["v"]
        except (ValueError, KeyError, TypeError) as exc:
            raise AuthError("bad_token", f"token payload is malformed: {exc!r}") from exc
        if version != TOKEN_VERSION or claims.role not in ROLES:
            raise AuthError("bad_token", f"token version {version!r} or role is not supported")
        if not isinstance(claims.name, str) or not isinstance(claims.reusable, bool):
            raise AuthError("bad_token", "token name must be a string and 'm' a boolean")
        try:
            read_id(claims.participant, "participant")
        except OpRejected as exc:
            raise AuthError("bad_token", exc.message) from exc
        if self._clock.now() >= claims.expires:
            raise AuthError("expired", f"token expired at {claims.expires:.0f}")
        if session is not None and claims.session != session and not claims.is_admin:
            raise AuthError(
                "wrong_session", f"token is for session {claims.session!r}, not {session!r}"
            )
        return claims


def load_secret(data_dir: str | Path) -> bytes:
    """The signing secret of a data dir, created (0600) on first use.

    Raises PermissionError if the key file is readable or writable by group or others.
    """
    data_dir = Path(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
    path = data_dir / SECRET_FILE
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        mode = stat.S_IMODE(path.stat().st_mode)
        if mode & 0o077:
            raise PermissionError(
                f"{path} has mode {mode:o}; it must be readable by its owner only (chmod 600)"
            ) from None
        text = path.read_text().strip()
        try:
            return bytes.fromhex(text)
        except ValueError as exc:
            raise ValueError(f"{path} does not hold a hex secret") from exc
    with os.fdopen(fd, "w") as handle:
        handle.write(secrets.token_hex(32) + "\n")
        handle.flush()
        os.fsync(handle.fileno())
    return load_secret(data_dir)


def signer_for(data_dir: str | Path, clock: Clock | None = None) -> TokenSigner:
    """A TokenSigner over the data dir's secret."""
    return TokenSigner(load_secret(data_dir), clock)
