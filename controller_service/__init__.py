"""Ensemble controllers behind one interface, and the service that runs them on the bus."""
