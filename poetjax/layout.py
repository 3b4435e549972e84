"""The controller's weight layout, free of JAX so gymnasium-side worker processes import it fast.

A 24-40-40-4 network without biases: one flat (2720,) vector holds the row-major (24,40), (40,40),
(40,4) blocks. ``unflatten`` slices any array type with that layout (numpy or JAX).
"""

OBS_DIM = 24
HIDDEN = (40, 40)
ACT_DIM = 4
LAYER_SIZES = (OBS_DIM, *HIDDEN, ACT_DIM)
SHAPES = tuple(zip(LAYER_SIZES[:-1], LAYER_SIZES[1:]))  # ((24,40),(40,40),(40,4))
NUM_WEIGHTS = sum(a * b for a, b in SHAPES)  # 2720


def unflatten(weights):
    """Split flat weights (2720,) into the three matrices (24,40), (40,40), (40,4)."""
    mats, off = [], 0
    for a, b in SHAPES:
        mats.append(weights[off:off + a * b].reshape(a, b))
        off += a * b
    return tuple(mats)
