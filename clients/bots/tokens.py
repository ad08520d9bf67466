"""Sessions and join tokens for a bot run: minted from the server's data dir (as ``lattice
token`` does) or through the HTTP API with an admin or host token."""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any

import aiohttp

from clients.bots.config import RunConfig, RunError


class DataDirMinter:
    """Mints tokens with the secret in the server's data dir, as ``lattice token`` does.

    ``create``: make the dir and its secret if missing (a relay checks no signature); a
    server's dir must already hold ``secret.key``, or every token would be refused as forged.
    """

    def __init__(self, data_dir: Path, *, create: bool = False) -> None:
        from session.auth import SECRET_FILE, signer_for

        if not create and not (Path(data_dir) / SECRET_FILE).is_file():
            raise RunError(
                f"{data_dir} has no {SECRET_FILE}: pass the server's --data dir (or --token)"
            )
        self.data_dir = Path(data_dir)
        try:
            self.signer = signer_for(self.data_dir)
        except (PermissionError, ValueError) as exc:
            raise RunError(str(exc)) from exc

    async def create_session(self, session: str) -> None:
        from session.cli import ensure_session

        await ensure_session(self.data_dir, session)

    async def token(self, session: str, role: str, participant: str, name: str) -> str:
        return self.signer.mint(session, role, participant=participant, name=name)

    def admin_token(self) -> str:
        from session.auth import ADMIN_SESSION

        return self.signer.mint(ADMIN_SESSION, "host", name="bots-admin", ttl=3600.0)


class HttpMinter:
    """Creates sessions and mints tokens through the HTTP API with an admin or host token."""

    def __init__(self, url: str, token: str) -> None:
        self.url = url.rstrip("/")
        self.bearer = token
        claims = _unverified_claims(token)
        session = claims.get("s")
        if not isinstance(session, str):
            raise RunError(f"--token names no session (s={session!r})")
        self.session: str = session
        self.is_admin = self.session == "*"
        if not self.is_admin and claims.get("r") != "host":
            raise RunError(
                f"--token is a {claims.get('r')!r} token; bots need an admin token or a host "
                "token of the session to mint one token per bot"
            )
        self._http: aiohttp.ClientSession | None = None

    async def _post(self, path: str, body: dict) -> tuple[int, dict]:
        if self._http is None:
            self._http = aiohttp.ClientSession()
        headers = {"Authorization": f"Bearer {self.bearer}"}
        async with self._http.post(self.url + path, json=body, headers=headers) as resp:
            return resp.status, await resp.json()

    async def create_session(self, session: str) -> None:
        if not self.is_admin:
            if session != self.session:
                raise RunError(f"a host token of {self.session!r} cannot create {session!r}")
            return
        status, body = await self._post("/api/sessions", {"session": session})
        if status not in (201, 409):
            raise RunError(f"creating session {session!r}: {status} {body}")

    async def token(self, session: str, role: str, participant: str, name: str) -> str:
        status, body = await self._post(
            f"/api/sessions/{session}/tokens",
            {"role": role, "name": name, "participant": participant},
        )
        if status != 201:
            raise RunError(f"minting a {role} token for {session!r}: {status} {body}")
        return body["token"]

    def admin_token(self) -> str | None:
        return self.bearer if self.is_admin else None

    async def close(self) -> None:
        if self._http is not None:
            await self._http.close()


def _unverified_claims(token: str) -> dict:
    body = token.partition(".")[0]
    try:
        return json.loads(base64.urlsafe_b64decode(body + "=" * (-len(body) % 4)))
    except ValueError as exc:
        raise RunError(f"--token is not a lattice token: {exc}") from None


def minter_for(config: RunConfig) -> DataDirMinter | HttpMinter:
    if config.data_dir is not None:
        return DataDirMinter(config.data_dir, create=config.target == "relay")
    assert config.token is not None
    return HttpMinter(config.url, config.token)


def session_names(config: RunConfig, run_id: str, minter: Any) -> list[str]:
    if isinstance(minter, HttpMinter) and not minter.is_admin:
        if config.sessions != 1:
            raise RunError("a host token names one session: use --sessions 1 or an admin token")
        return [minter.session]
    return [f"bots-{config.scenario}-{run_id}-{k}" for k in range(config.sessions)]
