"""Masking secrets in URLs before a URL is stored (manifests, traces) or printed.

A URL may carry credentials in two places: its user-info (``http://user:PW@host/v1``)
and its query (``?api_key=...``). :func:`redact_url` drops the first and masks the
value of every query parameter whose name looks secret; :func:`redact_urls` does that
for every URL inside a longer text (a command line argument like ``--base-url=URL``).

>>> redact_url("https://bob:hunter2@api.example.com:8443/v1?api_key=abc&x=1")
'https://[redacted]@api.example.com:8443/v1?api_key=[redacted]&x=1'
>>> redact_urls("--base-url=http://h/v1?token=t0k")
'--base-url=http://h/v1?token=[redacted]'
"""

from __future__ import annotations

import re
import urllib.parse

MASK = "[redacted]"
#: Query parameter names (lowercased, ``-`` read as ``_``) whose values are masked.
SECRET_WORDS = ("key", "token", "secret", "password", "passwd", "pwd", "sig", "signature", "auth", "credential",
                "session", "bearer")
_URL = re.compile(r"[A-Za-z][A-Za-z0-9+.-]*://\S+")


def secret_name(name: str) -> bool:
    """Whether a query parameter called `name` probably holds a secret (``api_key``, ``X-Amz-Signature``...)."""
    words = re.split(r"[^a-z0-9]+", name.lower().replace("-", "_"))
    joined = "".join(words)
    return any(word in SECRET_WORDS for word in words) or any(joined.endswith(w) for w in SECRET_WORDS)


def _query(query: str) -> str:
    parts = []
    for item in query.split("&"):
        name, sep, value = item.partition("=")
        if sep and value and secret_name(urllib.parse.unquote_plus(name)):
            value = MASK
        parts.append(f"{name}{sep}{value}")
    return "&".join(parts)


def redact_url(url: str) -> str:
    """`url` with its user-info replaced by ``[redacted]`` and secret query values masked.

    Text that does not parse as a URL is returned with anything before an ``@`` masked.
    """
    try:
        parts = urllib.parse.urlsplit(url)
        netloc = parts.netloc
        if "@" in netloc:
            netloc = MASK + "@" + netloc.rpartition("@")[2]
        return urllib.parse.urlunsplit((parts.scheme, netloc, parts.path, _query(parts.query), parts.fragment))
    except ValueError:
        return MASK + "@" + url.rpartition("@")[2] if "@" in url else url


def redact_urls(text: str) -> str:
    """`text` with every URL in it passed through :func:`redact_url`."""
    return _URL.sub(lambda match: redact_url(match.group(0)), text)
