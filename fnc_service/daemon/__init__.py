"""The daemon: many named instances served over Zenoh.

=====================  ==========================================================
``signals``            the entry point: stop signals and SIGUSR1 noted from the start
``cli``                ``fnc-service``: serve, check-config, build-kernels; exit codes
``config``             the validated service configuration (TOML)
``zenoh_config``       the Zenoh session configurations derived from it
``service``            the Zenoh adapter: parses, dispatches, publishes
``registry``           the named instances of one data directory
``instance``           one instance: steps, streams, holes, model and store
``feedback``           an instance's reward intake: at_seq, waiting rewards, feedback streams
``waiters``            predicts waiting for a ``min_seq``
``querypool``          the threads that answer queries
``logs``               logging set-up
=====================  ==========================================================
"""
