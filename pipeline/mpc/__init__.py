"""The model-predictive controller: the Appendix cost (cost.py), the sampling planners
(planner.py) and the controller that re-plans every block (controller.py).  Sits above
``models`` and ``data`` (it imports them; they never import it)."""
