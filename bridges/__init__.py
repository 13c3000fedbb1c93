"""The wire: links by name (serial/pty, UDP, TCP: `Link`), the MAVLink HIL codec, signing, link
faults, and can/ (python-can buses, DroneCAN). Imports no other layer: it knows bytes, not physics."""
