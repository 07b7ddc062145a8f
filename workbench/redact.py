"""Mask the secrets a URI can carry before it is logged, printed or tagged.

Tracking URIs and Optuna storage URLs may hold credentials (``http://user:password@host:5000``,
``postgresql://user:password@host/db``, ``...?password=...``). Everything the workbench writes where
others read it (MLflow params, tags and artifacts, results files, CLI output, error messages) goes
through :func:`mask_uri` (one URI) or :func:`mask_text` (free text such as a command line or an exception
message, with any number of URIs in it). The password is replaced by ``***``; the user name, host, port,
path and every other query parameter stay, so a masked URI still says which store was used. Masking is
idempotent, and text without credentials comes back unchanged.

Only what is shown is masked: the values the code connects with are never touched. The command line
also masks its own output streams (:func:`mask_output`), so a library's message or a traceback that
carries a credential shows masked too.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Mapping
from typing import Any, TextIO

MASK = "***"

# scheme://netloc/path?query#fragment; the RFC 3986 netloc ends at the first "/", "?" or "#", its userinfo
# at the last "@" (how urllib and requests read it).
_URI = re.compile(r"(?P<scheme>[A-Za-z][A-Za-z0-9+.\-]*://)(?P<netloc>[^/?#\s]*)(?P<rest>\S*)")
# SQLAlchemy (database URIs) reads ``user:password@`` with the password running to the first "@", "/"
# and "?" included; web URIs keep the RFC reading, where an "@" after the netloc belongs to the path.
_WEB_SCHEMES = frozenset({"http://", "https://", "file://"})
_SQLALCHEMY_USERINFO = re.compile(r"(?P<user>[^:/?#@\s]*):(?P<password>[^@\s]+)@")
# A URI inside free text ends at whitespace or a quote (command lines, repr() of strings, JSON).
_URI_IN_TEXT = re.compile(r"[A-Za-z][A-Za-z0-9+.\-]*://[^\s'\"<>`]+")
# Query parameters (and libpq ``key=value`` connection strings) whose value is a secret.
_SECRET_KEY = r"(?:[A-Za-z_\-]*(?:password|passwd|secret|token)|pwd|(?:api|access|secret|private)[_\-]?key)"
_QUERY_SECRET = re.compile(rf"(?i)(?P<key>[?&;]{_SECRET_KEY}=)(?P<value>[^&#;\s]+)")
_KEYVALUE_SECRET = re.compile(rf"(?i)(?P<key>(?<![\w\-]){_SECRET_KEY}=)(?P<value>[^\s&'\"]+)")


def mask_uri(uri: str) -> str:
    """``uri`` with the password of its userinfo and any secret query parameter replaced by ``***``.

    ``http://user:pw@host:5000`` -> ``http://user:***@host:5000``; ``postgresql://h/db?password=pw`` ->
    ``postgresql://h/db?password=***``. A URI without a password (``http://user@host``,
    ``sqlite:////abs/mlflow.db``) and a string that is no URI come back unchanged.
    """
    match = _URI.fullmatch(uri)
    if match is None:
        return uri
    scheme, netloc, rest = match["scheme"], match["netloc"], match["rest"]
    userinfo, at, hostport = netloc.rpartition("@")
    if at:
        user, colon, password = userinfo.partition(":")
        if colon and password:
            netloc = f"{user}:{MASK}@{hostport}"
    elif scheme.lower() not in _WEB_SCHEMES:
        after = _SQLALCHEMY_USERINFO.match(netloc + rest)
        if after is not None:
            netloc, rest = f"{after['user']}:{MASK}@", (netloc + rest)[after.end() :]
    rest = _QUERY_SECRET.sub(lambda m: m["key"] + MASK, rest)
    return f"{scheme}{netloc}{rest}"


def mask_text(text: str) -> str:
    """Free text (a command line, an error message, a param) with every URI in it masked, and
    ``password=...``-style pairs outside URIs (libpq connection strings) masked too."""
    masked = _URI_IN_TEXT.sub(lambda m: mask_uri(m[0]), text)
    return _KEYVALUE_SECRET.sub(lambda m: m["key"] + MASK, masked)


def mask_values(value: Any) -> Any:
    """A copy of nested mappings, lists and tuples with :func:`mask_text` applied to every string (keys
    kept); other values are returned as they are. For records written as JSON or flattened into params."""
    if isinstance(value, str):
        return mask_text(value)
    if isinstance(value, Mapping):
        return {k: mask_values(v) for k, v in value.items()}
    if isinstance(value, list):
        return [mask_values(v) for v in value]
    if isinstance(value, tuple):
        return tuple(mask_values(v) for v in value)
    return value


class MaskedStream:
    """A text stream that masks what it passes on to ``inner`` (:func:`mask_text`), a line at a time.

    Text is held until a newline, a carriage return (a progress bar's redraw) or :meth:`flush`, so a
    URI written in pieces is masked whole. Everything else (``isatty``, ``fileno``, ``encoding``) is
    ``inner``'s.
    """

    def __init__(self, inner: TextIO) -> None:
        self.inner = inner
        self._held = ""

    def write(self, text: str) -> int:
        self._held += text
        cut = max(self._held.rfind("\n"), self._held.rfind("\r"))
        if cut >= 0:
            ready, self._held = self._held[: cut + 1], self._held[cut + 1 :]
            self.inner.write(mask_text(ready))
        return len(text)

    def flush(self) -> None:
        if self._held:
            ready, self._held = self._held, ""
            self.inner.write(mask_text(ready))
        self.inner.flush()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def mask_output() -> None:
    """Mask everything this process writes to ``sys.stdout`` and ``sys.stderr`` (see :class:`MaskedStream`);
    calling it again changes nothing."""
    for name in ("stdout", "stderr"):
        stream = getattr(sys, name)
        if stream is not None and not isinstance(stream, MaskedStream):
            setattr(sys, name, MaskedStream(stream))
