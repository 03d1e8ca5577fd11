# The monitor's verdict on one frame set (one frame of each camera of the memory: one camera
# frame for a memory of one camera), published on ~/score for every scored frame set.
# Units: "cost units" are those of the transport cost D_A (a normalised Euclidean distance
# per patch, unitless).

# Stamp and frame_id of the camera frame that was scored (copied from the image message; of
# the first camera's frame, which anchors the frame set, with several cameras).
std_msgs/Header header

# Name of the active threshold rule: cp_fused, cp_space, cp_time, gaussian or global_quantile.
string rule
# The anomaly score of the active rule and its threshold for this frame: the rule flags the
# frame when score > threshold (the same `score` as in fidel replay's scores.csv). The
# conformal rules: cp_fused the largest of its channels (visual deviation, place
# deviation, joint deviation, steps gone back), each in units of its calibrated scale;
# cp_time the normalised transport cost; cp_space the k-th largest normalised patch deviation (k from
# patch_fraction_threshold); all against the calibrated band width h. gaussian and
# global_quantile: transport_cost against its bound (cost units).
float32 score
float32 threshold
# D_A: optimal-transport cost between the frame's patch features and the matched memory
# step (cost units), and the calibrated mean of nominal demonstrations there. With several
# cameras this and patch_fraction and place_score are the first camera's (every camera's
# are in `cameras`).
float32 transport_cost
float32 transport_cost_mean
# Index of the matched memory step (0 .. T-1) and the task progress it stands for, in [0, 1].
uint32 memory_step
float32 progress
# Fraction of watched (unmasked) patches above their per-patch conformal bound, in [0, 1],
# and the fraction above which cp_space flags the frame.
float32 patch_fraction
float32 patch_fraction_threshold
# Normalised distance of the joint state to the demonstrations' joints near the matched
# step (per joint the smallest over the steps within the memory's joint_window, RMS over
# joints, in standard deviations); NaN when the frame had no usable joint state.
float32 joint_score
# Where things are: per patch its cost to the best memory patch within 2 patches of the
# same place at the matched step, the mean of the largest 5 % (cost units): the fused rule's
# place channel before its calibration.
float32 place_score
# Seconds of camera time since the previously scored frame (header stamp difference).
float32 elapsed_s
# Decision of the active rule, after debouncing.
bool anomaly
# Raw decisions of the rules (not debounced). The monitor decides only the active rule
# on each frame: its flag is always set, the others stay false unless the node runs with
# compare_rules:=true, which decides every rule, to compare them.
bool anomaly_cp_fused
bool anomaly_cp_time
bool anomaly_cp_space
bool anomaly_gaussian
bool anomaly_global_quantile
# Seconds from the frame's arrival at the node to the publication of this message (with
# several cameras: from the arrival of the frame that completed the frame set).
float32 latency_s
# The channel that crossed the band on a frame set the active rule flags (before
# debouncing), '' on the others: cp_fused visual, place, joint or regress, a camera's own
# prefixed with the camera's name in a memory of several (wrist/visual); the other rules
# their own (visual, patches). As `channel` in fidel replay's scores.csv.
string channel
# Each camera's part of the frame set, in the memory's camera order (one entry for a memory
# of one camera).
CameraScore[] cameras
