"""``--web [HOST:]PORT``: where the console listens, and the socket bound before the campaign starts.

The socket is bound (not yet listening) while the command line is read, so that a port in use is a
one-line error before anything is written; it starts listening only once the token, if any, is on disk.
"""

from __future__ import annotations

import ipaddress
import socket
from dataclasses import dataclass

from drivers.errors import UsageError

# Only this address is served without a token (docs/web-console.md, "Security").
TOKENLESS_HOST = "127.0.0.1"
DEFAULT_HOST = TOKENLESS_HOST
USAGE = "expected [HOST:]PORT with HOST an IP address and PORT 0 … 65535 (0: any free port)"


@dataclass(frozen=True)
class Bind:
    host: str
    port: int

    @property
    def needs_token(self) -> bool:
        return self.host != TOKENLESS_HOST


def parse_bind(text: str, option: str = "--web") -> Bind:
    """``8470``, ``127.0.0.2:8470`` or ``[::1]:8470``; a UsageError (one line, exit 2) otherwise."""
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host = DEFAULT_HOST
    host = host.removeprefix("[").removesuffix("]")
    try:
        port = int(port_text)
        address = ipaddress.ip_address(host)
    except ValueError:
        raise UsageError(f"{option} {text!r}: {USAGE}") from None
    if not 0 <= port <= 65535:
        raise UsageError(f"{option} {text!r}: {USAGE}")
    return Bind(str(address), port)


class Listener:
    """A socket bound to ``bind`` (``listen()`` is the server's): a port in use is refused here."""

    def __init__(self, bind: Bind, option: str = "--web") -> None:
        family = socket.AF_INET6 if ipaddress.ip_address(bind.host).version == 6 else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_STREAM)
        try:
            self.sock.bind((bind.host, bind.port))
        except OSError as exc:
            self.sock.close()
            raise UsageError(
                f"{option} {bind.host}:{bind.port}: cannot listen there ({exc.strerror})"
            ) from None
        self.bind = Bind(bind.host, self.sock.getsockname()[1])

    @property
    def url(self) -> str:
        host = f"[{self.bind.host}]" if ":" in self.bind.host else self.bind.host
        return f"http://{host}:{self.bind.port}/"

    def close(self) -> None:
        self.sock.close()


def open_listener(text: str, option: str = "--web") -> Listener:
    return Listener(parse_bind(text, option), option)
