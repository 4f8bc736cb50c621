"""The fleet dashboard: a web page fed live from Zenoh (`sacplanner dashboard`)."""
