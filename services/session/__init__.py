"""The session conductor service (see :mod:`services.session.conductor`)."""
