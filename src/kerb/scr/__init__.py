"""The SCR protocol of TORCS's ``scr_server`` robot (UDP, text messages).

``kerb.scr.codec`` formats and parses the messages, ``kerb.scr.server.SCRServer`` serves the
embedded simulator to SCR clients, ``kerb.scr.client.SCRClient`` talks to any SCR server (real
TORCS included), and ``kerb.apps.cli.serve.add_serve_parser`` adds ``kerb serve`` to the command
line.
"""

DEFAULT_HOST = "127.0.0.1"
"""Address kerb's server binds unless told otherwise (TORCS binds all interfaces)."""
DEFAULT_PORT = 3001
"""UDP port of car 0, as TORCS's ``scr_server`` robot 0 (robot k: 3001 + k)."""
MAX_CARS = 10
"""Cars (ports) per server, as TORCS's ten ``scr_server`` robots."""
