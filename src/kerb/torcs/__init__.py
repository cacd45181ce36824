"""Real TORCS with kerb's SCR bridge (the ``kerb_scr`` robot module in the repository's ``torcs/``).

``kerb torcs install`` builds and installs the bridge; ``kerb torcs run --track T`` runs TORCS
headless with it, so SCR clients (``kerb/TorcsSCR-v0``) drive real TORCS. See
:mod:`kerb.torcs.bridge` for the Python helpers.
"""

from kerb.torcs.bridge import (
    DEFAULT_PORT,
    MODULE,
    HeadlessRace,
    TorcsError,
    TorcsInstall,
    find_torcs,
    install_bridge,
    track_category,
    write_race_xml,
)

__all__ = [
    "DEFAULT_PORT",
    "MODULE",
    "HeadlessRace",
    "TorcsError",
    "TorcsInstall",
    "find_torcs",
    "install_bridge",
    "track_category",
    "write_race_xml",
]
