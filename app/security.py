"""Token generation and hashing. Tokens are high-entropy, so a SHA-256 digest is a safe store."""
from __future__ import annotations

import hashlib
import hmac
import secrets


def new_admin_token() -> str:
    return "csa_" + secrets.token_urlsafe(32)


def new_submit_token() -> str:
    return secrets.token_urlsafe(24)


def new_assignment_id() -> str:
    return secrets.token_hex(16)


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8", "surrogatepass")).hexdigest()


def token_matches(token: str, token_hash: str) -> bool:
    return hmac.compare_digest(hash_token(token), token_hash)


def receipt_for(assignment_id: str, secret: str) -> str:
    """A verifiable receipt for platforms (MTurk) that the answer was stored by us."""
    return hmac.new(secret.encode(), assignment_id.encode(), hashlib.sha256).hexdigest()[:32]
