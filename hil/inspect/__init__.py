"""Looking at runs: the Rerun view (`hil view`) and the self-contained report.html.
May import hil.record, bridges and sim_server."""
