"""Token generation and hashing. Tokens are high-entropy, so a SHA-256 digest is a safe store."""
from __future__ import annotations

import base64
import hashlib
import hmac
import re
import secrets
import unicodedata
from datetime import datetime, timedelta, timezone

SUBMIT_TOKEN_PREFIX = "cst_"  # tells a worker's token from an admin's ("csa_") without a database read
WORKER_TOKEN_PREFIX = "csw_"  # a worker session's bearer token (the pages carry it in a cookie)


def new_admin_token() -> str:
    return "csa_" + secrets.token_urlsafe(32)


def new_submit_token() -> str:
    return SUBMIT_TOKEN_PREFIX + secrets.token_urlsafe(24)


def new_assignment_id(now: datetime) -> str:
    """32 hex digits: the lease's time in ms (12), then 80 random bits (20).

    Why time first: ids that grow with time are inserted at the right edge of the primary-key and
    answers' unique indexes, where a group commit's inserts share a page or two; random ids put each
    insert on a page of its own, which the commit then writes out in full (on SQLite 1.4-1.9 of a pair's
    5.7-7.9 WAL pages, docs/performance.md, "no submit-token index"). Unguessable still; the submit token is
    the credential."""
    if now.tzinfo is None:
        now = now.astimezone()  # a naive time is local time, as `datetime.timestamp` takes it
    # Integer arithmetic: `timestamp() * 1000` rounds, and put 2243-01-01 00:00:00.001 in the millisecond before.
    return f"{(now - _EPOCH) // _MILLISECOND:012x}{secrets.token_hex(10)}"


_EPOCH = datetime(1970, 1, 1, tzinfo=timezone.utc)
_MILLISECOND = timedelta(milliseconds=1)


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8", "surrogatepass")).hexdigest()


def token_matches(token: str, token_hash: str) -> bool:
    return hmac.compare_digest(hash_token(token), token_hash)


def new_worker_token() -> str:
    return WORKER_TOKEN_PREFIX + secrets.token_urlsafe(32)


def receipt_for(assignment_id: str, secret: str) -> str:
    """A verifiable receipt for platforms (MTurk) that the answer was stored by us: an HMAC under the
    server's key, which no worker holds (the submit token's digest was one the worker could compute)."""
    return hmac.new(secret.encode(), b"receipt:" + assignment_id.encode(), hashlib.sha256).hexdigest()[:32]


def sign(secret: str, purpose: str, message: str) -> str:
    digest = hmac.new(secret.encode(), f"{purpose}:{message}".encode(), hashlib.sha256).digest()
    return base64.urlsafe_b64encode(digest[:18]).decode()


def make_invite(secret: str, project_id: int, expires: datetime) -> tuple[str, str]:
    """(invitation token, the worker id it stands for): one person's signed, expiring link to one project."""
    nonce = secrets.token_hex(8)
    message = f"{project_id}.{nonce}.{int(expires.timestamp())}"
    return f"{message}.{sign(secret, 'invite', message)}", f"inv-{nonce}"


def read_invite(secret: str, token: str, project_id: int, now: datetime) -> str:
    """The worker id of a valid invitation to this project; ValueError saying why not."""
    parts = token.split(".")
    if len(parts) != 4 or not all(parts):
        raise ValueError("this invitation link is malformed")
    pid, nonce, expires, mac = parts
    if not hmac.compare_digest(mac, sign(secret, "invite", f"{pid}.{nonce}.{expires}")):
        raise ValueError("this invitation link is not valid")
    if pid != str(project_id):
        raise ValueError("this invitation is for another project")
    if not expires.isdigit() or int(expires) <= now.timestamp():
        raise ValueError("this invitation link has expired")
    return f"inv-{nonce}"


def participant_code(secret: str, project_id: int, source: str, external_id: str) -> str:
    """A completion code of one participant (`completion_code_per_participant`): checkable by us, not
    guessable or shareable between participants."""
    return sign(secret, "code", f"{project_id}:{source}:{external_id}")[:12].upper().replace("-", "X").replace("_", "Y")


# ------------------------------------------------------------------ worker ids ---------------------
# One person must not become several by spelling: ids are NFKC-normalised and trimmed (fullwidth letters
# become ASCII), then must be ASCII letters, digits and `. _ @ : + -` (platform ids all are): a
# look-alike letter (Cyrillic `а`), a zero-width or bidi mark or a control character is refused.
_WORKER_ID = re.compile(r"[A-Za-z0-9._@:+\-]{1,200}")


def normalise_worker_id(value: str, name: str = "worker_id") -> str:
    """The id as stored, or ValueError with a message a worker can act on."""
    text = unicodedata.normalize("NFKC", value).strip()
    if not text:
        raise ValueError(f"{name} is empty")
    bad = [c for c in text if unicodedata.category(c) in ("Cc", "Cf", "Zl", "Zp") or c.isspace()]
    if bad:
        raise ValueError(f"{name} must not contain control, format, bidi or space characters "
                         f"(found {', '.join(f'U+{ord(c):04X}' for c in bad[:3])})")
    if len(text) > 200:
        raise ValueError(f"{name} is longer than 200 characters")
    if not _WORKER_ID.fullmatch(text):
        odd = [c for c in text if not _WORKER_ID.fullmatch(c)]
        raise ValueError(f"{name} may hold only ASCII letters, digits and . _ @ : + - "
                         f"(found {', '.join(f'U+{ord(c):04X}' for c in odd[:3])})")
    return text


def escaped_id_parts(value: str) -> list[tuple[str, bool]]:
    """An id as runs of printable ASCII and visible escapes (`\\u{0430}` for a Cyrillic a), each with
    whether it is an escape: the console shows escapes apart, so look-alike ids read differently."""
    parts: list[tuple[str, bool]] = []
    for c in value:
        if 0x20 < ord(c) < 0x7F and c != "\\":  # a backslash too, so that no id spells an escape
            if parts and not parts[-1][1]:
                parts[-1] = (parts[-1][0] + c, False)
            else:
                parts.append((c, False))
        else:
            parts.append((f"\\u{{{ord(c):04x}}}", True))
    return parts


def escaped_id(value: str) -> str:
    """An id as the console shows it: anything outside printable ASCII as a visible escape."""
    return "".join(text for text, _ in escaped_id_parts(value))
