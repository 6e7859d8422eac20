"""Worker sessions: first contact of a worker with a project, and the credential every lease and answer
presents afterwards."""
from __future__ import annotations

from datetime import datetime

from sqlalchemy.orm import Session

from app.security import hash_token, new_worker_token
from app.services.errors import Conflict, Forbidden, Invalid, NotFound
from app.worker_core.requests import SessionClaim, SessionOpened, SessionRequest
from app.worker_core.worker_sql import WorkerTx, in_session

CREDENTIAL_REQUIRED = ("a worker credential is required: open a worker session (POST "
                       "/api/v1/projects/{project_id}/sessions, or the task page) and send its worker token as "
                       "`Authorization: Bearer <worker_token>`")

IDENTITY_SOURCES = {"open": "local", "invite": "invite", "prolific": "prolific", "mturk": "mturk"}


def open_session_in(tx: WorkerTx, request: SessionRequest) -> SessionOpened:
    """First contact: a worker session of this project for the claimed worker, in `tx`.

    The claim must come through the project's identity mode (a Prolific claim for the project's own study);
    the worker is found or created; a worker who has a session in this project already is refused with
    409, so nobody else takes over their lease, their token or their budget by naming them. When more
    sessions of the project than `address_lease_cap` come from one address, all of them get that cap on
    their active leases (counted at each lease from then on)."""
    project_id, claim, now, address_lease_cap = (request.project_id, request.claim, request.now,
                                                 request.address_lease_cap)
    project = tx.first("project_identity", {"pid": project_id})
    if project is None:
        raise NotFound(f"project {project_id} not found")
    identity, config = project[0], tx.dialect.read_json(project[1]) or {}
    if claim.mode != identity:
        raise Forbidden(WRONG_MODE.get(identity, "this project does not take workers this way"))
    if identity == "prolific":
        study = str(config.get("prolific_study_id") or "")
        if not study:
            raise Forbidden("this project has no prolific_study_id configured: an admin must set it")
        if claim.platform_study != study:
            raise Forbidden("this link's STUDY_ID is not this project's study")
        if not claim.platform_session:
            raise Invalid("a Prolific link must carry SESSION_ID")
    if identity == "mturk" and not (claim.platform_session and claim.platform_study):
        raise Invalid("an MTurk link must carry assignmentId and hitId")
    source = IDENTITY_SOURCES[identity]
    worker_id, blocked, _ = _worker_of(tx, source, claim.external_id, now)
    if blocked:
        raise Forbidden(f"worker {claim.external_id!r} is blocked from this service")
    taken = Conflict(f"worker id {claim.external_id!r} already has a session in this project: continue where "
                     "it started (the same browser, or the client that holds its worker token)")
    if tx.first("session_of_worker", {"pid": project_id, "wid": worker_id}) is not None:
        raise taken
    cap = None
    if address_lease_cap and claim.client_ip:
        if tx.first("address_sessions", {"pid": project_id, "ip": claim.client_ip})[0] + 1 > address_lease_cap:
            cap = address_lease_cap
            tx.run("cap_address", {"pid": project_id, "ip": claim.client_ip, "cap": cap})
    token = new_worker_token()
    token_hash = hash_token(token)
    tx.run("insert_session", {"pid": project_id, "wid": worker_id, "th": token_hash, "ip": claim.client_ip,
                              "ua": (claim.user_agent or "")[:300] or None, "study": claim.platform_study,
                              "psession": claim.platform_session, "cap": cap, "now": tx.dialect.when(now)})
    if tx.cursor.rowcount == 0:
        raise taken  # another process opened it at the same moment
    return SessionOpened(token, token_hash, worker_id, claim.external_id)


WRONG_MODE = {
    "invite": "this project takes workers by invitation link only: open the link you were sent",
    "prolific": "this project takes workers from its Prolific study only: open it from Prolific",
    "mturk": "this project takes workers from Mechanical Turk only: open it from the HIT",
    "open": "this project takes a worker_id, not a platform link",
}


def _worker_of(tx: WorkerTx, source: str, external_id: str, now: datetime):
    """(id, blocked, flagged) of a worker, created when seen for the first time."""
    params = {"source": source, "eid": external_id}
    found = tx.first("worker", params)
    if found is not None:
        return found
    tx.run("insert_worker", {**params, "no": False, "skill": "{}", "now": tx.dialect.when(now)})
    return tx.first("worker", params)


def open_session(session: Session, project_id: int, claim: SessionClaim, now: datetime,
                 address_lease_cap: int = 0) -> SessionOpened:
    """`open_session_in` in the session's own transaction (for the pages and scripts)."""
    return in_session(session, open_session_in, SessionRequest(project_id, claim, now, address_lease_cap))
