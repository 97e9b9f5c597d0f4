"""vlasteer: learn what to say to a frozen VLA, and when to say nothing.

The seams are one module each (``environment``, ``vla``, ``language_policy``, ``narrator``,
``perturber``, ``improvement_head``, ``calibration``, ``executor``); backends live in the
package beside the seam they implement (``envs/``, ``vlas/``, ...).
"""

__version__ = "0.1.0"
