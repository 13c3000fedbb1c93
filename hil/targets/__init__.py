"""The flight controllers the bench can fly, one module each, in a table by name (`--fc NAME`).
May import hil.record, bridges and sim_server; never gcs, plans or bench."""
