"""The ci fusion rule: its core, its batch twin (`fleettrack.rules`)."""
