"""The trainer service: retraining jobs from the lake, on a schedule, on drift and on request.

* :mod:`services.trainer.policy`: drift, promotion and schedule decisions (pure).
* :mod:`services.trainer.training`: the candidate's fit and the models' scores on the lake's samples.
* :mod:`services.trainer.core`: :class:`TrainerCore`, checks and jobs against a registry API.
* :mod:`services.trainer.jobs`: :class:`JobOffers`, the job offer/claim protocol on the bus, and slots.
* ``__main__``: the service shell (``python -m services.trainer`` / ``neurogaze trainer``).
"""

__all__: list[str] = []
