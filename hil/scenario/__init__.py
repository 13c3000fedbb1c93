"""Power scenarios and replay (`hil replay`): a mission's phases flown, energy per phase.
May import hil.plans, hil.bench and the rooms below them."""
