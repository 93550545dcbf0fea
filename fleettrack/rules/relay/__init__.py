"""The relay fusion rule: its core, its batch twin and its wire form (`fleettrack.rules`)."""
