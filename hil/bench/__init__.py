"""The period and what paces it: one sim, one FC target, one recording, stepped by a clock.
May import hil.record, hil.targets, hil.gcs, bridges, devices and sim_server."""
