"""The Panda arm as LIBERO drives it (robosuite 1.4, OSC_POSE): controller scales and the hand's
geometry around the grip site, shared by the scripted experts (`expert`, `articulated`)."""

POS_SCALE, ROT_SCALE = 0.05, 0.5  # OSC_POSE output_max per unit action: metres, radians
OPEN_WIDTH = 0.08  # the Panda's open finger gap (m)
# The Panda hand's collision box around the grip site, measured in LIBERO's scenes (robosuite 1.4 panda):
HAND_HALF_ALONG = 0.105  # half length along the finger (closing) axis (m)
HAND_HALF_ACROSS = 0.035  # half width across it (m)
HAND_BOTTOM = 0.027  # the hand's lowest point above the grip site (m)
FINGER_REACH = 0.013  # the fingertips' lowest point below the grip site (m)
FINGER_HALF_ACROSS = 0.012  # half width of a finger across the closing axis (m)
