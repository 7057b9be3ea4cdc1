"""Error text for clients: server paths (temporary upload files, the registry, the flight database)
are the server's business, so a message sent to a client names no directory. The full message, path
and all, is for the server's log."""

from __future__ import annotations

import re

UPLOAD_PREFIX = "trajcast-upload-"  # service.jobs names its temporary upload files so
SERVER_PATH = "<server path>"

# an absolute POSIX path of two or more segments, not glued to a word, a number or a URL scheme
# (udp:127.0.0.1:14550/1/1, 3/4 and and/or stay), and not one of the API's own /v1/... paths
_ABSOLUTE_PATH = re.compile(r"""(?<![\w.:/~-])/(?!v\d+/)(?:[^\s/'"`(),;:<>]+/)+[^\s/'"`(),;:<>]*""")


def _replace(match: re.Match[str]) -> str:
    name = match.group(0).rstrip("/").rsplit("/", 1)[-1]
    if name.startswith(UPLOAD_PREFIX):  # the client's own upload: "upload.csv:5: not a number"
        suffix = name.rsplit(".", 1)[-1] if "." in name else ""
        return f"upload.{suffix}" if suffix else "upload"
    return SERVER_PATH


def client_text(text: str) -> str:
    """``text`` with every absolute server path replaced: the client's upload by ``upload.<suffix>``,
    any other path by ``<server path>``."""
    return _ABSOLUTE_PATH.sub(_replace, text)
