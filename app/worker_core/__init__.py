"""The worker core: a task is leased, answered and handed over, and never over-assigned.

One module per concept (docs/architecture.md maps them):

- `requests`: the typed requests the group commit queues (lease, answer, first contact) and the replies;
- `sessions`: first contact, a worker session and its credential;
- `leasing`: `lease_in` (one request), `lease_many` (a PostgreSQL batch), `lease_obstacles` (why a
  request cannot take the common path, for both);
- `answering`: `answer_in`, `answer_many`, `answer_obstacles`, the next lease after an answer, a return;
- `review`: an admin approves or rejects an answer;
- `hooks`: what the layer above registers to run around an answer (gold, adaptive redundancy, a build's
  next stage as a job: app/services/worker_hooks.py);
- `lease_order`: a project's lease order (the old one, or `risk_first`), as the lease query's ORDER BY;
- `worker_sql`: the fixed SQL, its small template language, and `WorkerTx`;
- `group_commit`: many requests to a transaction (`WorkerDispatcher`), `calls` its queued calls, and
  `db_process` the child process that runs PostgreSQL's batches.

The core imports nothing from `app/services` but its errors, so the services may import it freely.
"""
