"""Runtime for the small 14-DOF humanoid of Inoue et al., *Mobile Manipulation of Humanoids*.

Layers (see ``docs/architecture.md``): core (``errors``, ``config``, ``description``), model
(``model``), control (``control``), loop and outputs (``runner``, ``report``), composition root
(``cli``).  Units are SI everywhere; the world frame has x forward, y left, z up.
"""

__version__ = "0.1.0"
