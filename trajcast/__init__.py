"""trajcast: trajectory forecasts for small quadrotors (UTM), after Wang et al., "3-D Trajectory
Modeling for Unmanned Aerial Vehicles".

The distribution has three packages beside this one: ``sim`` (physics and datasets), ``models``
(trajectory models) and ``service`` (the API). This package holds what they share (the version,
the domain errors in :mod:`trajcast.errors`, the defaults in :mod:`trajcast.defaults`) and the
shell on top of them: :mod:`trajcast.cli`, the command line, and :mod:`trajcast.bench`, the
benchmarks. ``sim``, ``models`` and ``service`` import no module of the shell.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("trajcast")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
