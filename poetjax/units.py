"""Units shared by the body and the terrain: Box2D's BipedalWalker works in pixels, SCALE per metre."""

SCALE = 30.0  # pixels per metre, as in Box2D's BipedalWalker
