"""The thin websocket client lives in the torch-free client package, `ervla_client` (clients/ervla-client),
installable on a robot computer without torch; this name stays for code written against
`ervla.serve.client`."""

from __future__ import annotations

from ervla_client.websocket_client_policy import ServeError, WebsocketClientPolicy

__all__ = ["ServeError", "WebsocketClientPolicy"]
