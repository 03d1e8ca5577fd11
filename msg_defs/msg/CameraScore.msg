# One camera's part of a scored frame set (fidel_msgs/AnomalyScore.cameras), in the memory's
# camera order. Units as in AnomalyScore.

# The camera's name in the memory: from its topic (/wrist/image_raw -> wrist) or given as
# NAME=TOPIC when the memory was built; `camera` for a memory of one camera on the default
# topic.
string camera
# D_A of this camera's frame at the frame set's aligned step, and the calibrated mean of
# nominal demonstrations there (cost units).
float32 transport_cost
float32 transport_cost_mean
# Fraction of this camera's watched patches above their per-patch conformal bound, in [0, 1].
float32 patch_fraction
# This camera's place deviation before its calibration (as AnomalyScore.place_score).
float32 place_score
# This camera's channels of the fused rule (cp_fused), each in units of its calibrated scale,
# as the rule compares them with its one band (AnomalyScore.threshold under cp_fused): the
# visual deviation and the place deviation; NaN for a channel the memory did not calibrate.
float32 visual
float32 place
