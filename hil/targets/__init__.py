"""The flight controllers the bench can fly, one module each, registered by name (`--fc NAME`).
May import hil.record, bridges, devices, sim_server and ci's entry point; never gcs, plans or bench."""
