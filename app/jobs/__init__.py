"""The lab's jobs: their kinds and schemas (:mod:`~app.jobs.kinds`), the worker process an attempt runs in
(:mod:`~app.jobs.worker`) and what it does for each kind (:mod:`~app.jobs.runners`), where attempts run
(:mod:`~app.jobs.executors`: a process forked beside the server, or a Ray task) and the supervisor thread in the
web process that starts them (:class:`~app.jobs.supervisor.Supervisor`).

A job never runs in the web process, so training never slows the API. The worker reports through the
:class:`~app.db.JobStore`; the supervisor starts queued jobs under the concurrency limit and enforces cancel.
"""
