"""The emulated DoubleBee flight-controller firmware, run as its own process (`python -m ci`).

It is firmware, not part of the bench: it sees only the wire (the HIL link's MAVLink, the GCS
links' MAVLink, DroneCAN on its CAN bus) and imports nothing of the sim, and its only clock
is HIL_SENSOR.time_usec (wall time only in real time, for the HIL-lost failsafe and the
start-up announcement).

- fc.py: `FlightController`, the firmware logic without I/O (state, dispatch, CAN, mode entry)
- cycle.py: one control cycle per HIL_SENSOR
- modes.py: the mode manager's rules as a transition table
- failsafes.py: the failsafes and the one `disarm(reason)`
- mavlink_api.py: the GCS-facing handlers and the telemetry
- board.py: the process loop and its I/O (links, select, CAN bus, stats file, the CLI)
- estimator.py, controllers.py, can_out.py, params.py: the Mahony filter, the paper's mode
  controllers, the DroneCAN outputs and node monitor, the parameter store
"""
