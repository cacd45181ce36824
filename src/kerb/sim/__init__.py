"""The simulator: tracks, car, sensors, traffic, world and rendering (numpy + numba, no RL).

Imports go one way. :mod:`kerb.sim.track` is pure data and geometry and imports no loader; the
loaders import it (:mod:`kerb.sim.torcs_xml` reads TORCS track files, :mod:`kerb.sim.layouts`
holds the built-in layouts, the procedural generator and the name/path resolution). This
package's ``__init__``, above both, installs the loaders as the implementation of
``Track.from_torcs_xml``, ``Track.procedural`` and ``Track.load``, so those work whichever
``kerb.sim`` module was imported first.
"""

from __future__ import annotations

from kerb.sim import layouts, torcs_xml, track

track.install_loaders(
    track.TrackLoaders(
        from_torcs_xml=torcs_xml.read_torcs_track,
        procedural=layouts.procedural_track,
        load=layouts.resolve_track,
    )
)
