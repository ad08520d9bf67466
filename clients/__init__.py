"""Clients of the session server: the asyncio SessionClient, the pyvista viewer, and (in
clients/web) the browser client."""

from clients.client import ClientRejected, SessionClient, WouldBlock, parse_link

__all__ = ["ClientRejected", "SessionClient", "WouldBlock", "parse_link"]
