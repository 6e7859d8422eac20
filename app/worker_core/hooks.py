"""What the layer above does around an answer, registered once at startup by `app/services/worker_hooks.py`.

Why a registry: the core imports nothing of gold, adaptive redundancy or builds (which import the
consolidation models and the project services, which import the core's answer validation); it calls what
was registered here. Three hooks:

- `after_answer`: after every answer that counted, in the answer's transaction, on its `WorkerTx` (no
  ORM: a SQLite batch stays on the event loop). Heavy work is enqueued here as a durable job (app/jobs),
  never run inside the group commit: a build's next stage, an adaptive project's refit (which decides the
  tasks that reached their required answers: `SubmitResult.awaiting_decision`) and a worker's gold check
  (`SubmitResult.gold_worker_id`) are such jobs.
- `completion` and `gold_answered`: the plain path that the jobs replace, kept for the differential tests
  and benchmarks (`inline=True`, setting `after_answer_inline`): the crowd model decides a task that
  reached its required answers (`(status, required answers)`; it reads the answers, this one included),
  and the gold accuracy check runs, inside the answer's transaction, on the ORM.

A project that needs a hook nobody registered is refused with a RuntimeError (a 500), never answered as
if it had no such rule.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from sqlalchemy.orm import Session

from app.worker_core.requests import SubmitResult
from app.worker_core.worker_sql import WorkerTx

CompletionRule = Callable[[Session, int, int, int, int], tuple[str, int]]  # (session, project, task, count,
#                                                                            required) -> (status, required)
GoldCheck = Callable[[Session, int, int], None]  # (session, project, worker)
AfterAnswer = Callable[[WorkerTx, SubmitResult], None]


@dataclass
class AnswerHooks:
    completion: CompletionRule | None = None
    gold_answered: GoldCheck | None = None
    after_answer: list[AfterAnswer] = field(default_factory=list)
    inline: bool = False  # the plain path: decide and check gold in the answer's transaction

    def completion_rule(self) -> CompletionRule:
        if self.completion is None:
            raise RuntimeError("adaptive redundancy has no completion rule registered: call "
                               "app.services.worker_hooks.install() at startup")
        return self.completion

    def gold_check(self) -> GoldCheck:
        if self.gold_answered is None:
            raise RuntimeError("gold answers have no check registered: call app.services.worker_hooks.install() "
                               "at startup")
        return self.gold_answered


HOOKS = AnswerHooks()


def register(*, completion: CompletionRule, gold_answered: GoldCheck, after_answer: list[AfterAnswer],
             inline: bool = False) -> None:
    """Set every hook at once (again: replaced, so that installing twice changes nothing)."""
    HOOKS.completion = completion
    HOOKS.gold_answered = gold_answered
    HOOKS.after_answer = list(after_answer)
    HOOKS.inline = inline
