"""Still photos of a chrome ball without a marker: the ``--ball`` mode and its photo helpers.

``ballmode`` (``gleam-node run --ball auto|X,Y,R``: the ball's circle -> a camera-frame target),
``mirror_ball`` (a known environment rendered as a mirror-ball photo, and map agreement) and
``ballphoto`` (synthetic photos of a ball in a cluttered room, with ground truth, for tests and
benches). The circle itself is found by ``gleam_node.pose.ballfinder``.
"""
