"""Writing and reading runs: the MCAP recorder, the test record (measurements with units and
limits), the run file reader, the ground station's tlog and the recording's provenance.
May import bridges and sim_server; no other room of hil (it knows no bench)."""
