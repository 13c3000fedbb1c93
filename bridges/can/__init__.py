"""CAN side of the bench: python-can buses, DroneCAN framing and DSDL, a socketcand hub."""
