"""Emulated hardware at the far end of the wire: devices that speak a bus protocol of their own
and act on the physics, as the real parts would (the CAN servo and wheel nodes). Neither the
plant (sim_server) nor the wire (bridges): they read the plant and talk on the wire."""
