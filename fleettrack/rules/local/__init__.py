"""The local fusion rule: its core, its batch twin (`fleettrack.rules`)."""
