"""Durability: what an instance has acknowledged survives a crash.

=====================  ==========================================================
``store``              :class:`InstanceStore`, the one owner of an instance's durability
                       (``durable_seq``, ``durable_completed``)
``framing``            the one on-disk format: a file header and CRC'd records
``journal``            the journal segments and their records
``snapshots``          the snapshot files and the names of an instance directory's files
``recovery``           rebuilding an instance directory's state after a crash (a value)
``flusher``            the thread that fsyncs journals on an interval, owned explicitly
``datadir``            the data directory's lock (one daemon per directory)
=====================  ==========================================================
"""
