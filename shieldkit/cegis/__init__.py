"""The ``cegis`` method (not in the paper): counterexample-guided shield training.

One module a job: ``rows`` (what a search returns), ``store`` (the counterexample store and the
minibatches that draw from it), ``gridworld`` and ``overcooked`` (the two environments'
searches), ``overcooked_geometry`` (where Overcooked's chefs can collide), ``search`` (the entry
point of both searches) and ``schedule`` (``CegisSchedule``: when the trainer searches,
corrects and repairs). The method, its assumptions and its measurements: docs/design.md.
"""
