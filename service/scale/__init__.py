"""Scale-out on Redis (docs/scale.md): several ``trajcast serve`` replicas sharing one live picture.

Without ``TRAJCAST_REDIS_URL`` none of this runs and the service is the one process it always was.
With it:

- :mod:`.config` the settings of a replica (the Redis URL, password, TLS, key prefix, cells, leases),
  checked at start-up; :mod:`.connection` the client (plain Redis or Redis Cluster) built from them;
- :mod:`.keys` every key, namespaced by the prefix and hash-tagged so that a cell's keys share a shard;
- :mod:`.cells` the spatial cells of the shared ENU frame that partition the live cycle's work;
- :mod:`.leases` which replica owns which cell (leases that expire pass a cell on);
- :mod:`.ingest` samples in: what a replica's bridge accepted goes to per-cell Redis Streams, and
  every replica's bridge is fed from them (duplicates from several ground links dropped);
- :mod:`.shared` declared plans and intents shared by every replica;
- :mod:`.results` each owner's cycle results published per cell, and merged into one picture;
- :mod:`.node` one replica's part, cycle by cycle.
"""
