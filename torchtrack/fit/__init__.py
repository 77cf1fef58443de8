"""One frame's fit, the paper's method: occluding contours (``contour``), the edge search along
their normals with ambiguity weights (``edges``) and the feet's shadows (``shadows``), the damped
Gauss-Newton step (``solver``, ``stages``) driven by ``tracker.Tracker``, and the silhouettes and
E_S (``render``)."""
