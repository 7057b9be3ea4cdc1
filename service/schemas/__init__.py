"""Request and response schemas of the REST API, kept apart; what clients of the live stream send."""
