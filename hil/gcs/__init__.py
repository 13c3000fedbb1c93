"""The ground-station side: the plan's clients (pymavlink, MAVSDK), the replayer, and the
telemetry rows the recording decodes. May import bridges only: the bench is a protocol here."""
