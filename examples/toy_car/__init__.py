"""The paper's toy-car experiment: a kinematic bicycle on a stadium track with a pedestrian event.

Run the three-method comparison with ``python -m examples.toy_car``.
"""
