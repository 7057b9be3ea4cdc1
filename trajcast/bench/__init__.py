"""The benchmarks: each measures one part of trajcast on this machine and prints a table of rows.

Most run as ``trajcast bench NAME`` (the table of subcommands is :mod:`trajcast.cli.bench`):
``sim`` (:mod:`.sim`), ``train`` and ``rollout`` (:mod:`.models`), ``fleet`` (:mod:`.fleet`),
``ingest`` (:mod:`.ingest`), ``conflicts`` (:mod:`.conflicts`), ``forecast-http``
(:mod:`.forecast_http`). Others run as modules: ``python -m trajcast.bench.hostile`` (hostile
senders and heavy requests against a running service), ``python -m trajcast.bench.signing``,
``python -m trajcast.bench.conflicts --dense``; :mod:`.decode` is the decoder's bench and the
capture the signing bench replays. :mod:`.common` holds what they share: best-of timing and the
table printer. Nothing in ``sim``, ``models`` or ``service`` imports this package.
"""
