# The monitor's verdict on one camera frame, published on ~/score for every scored frame.
# Units: "score units" are those of the anomaly score D_A (a normalised Euclidean distance
# per patch, unitless); "rho units" are calibrated standard deviations of a patch's cost.

# Stamp and frame_id of the camera frame that was scored (copied from the image message).
std_msgs/Header header

# Anomaly score D_A: optimal-transport cost between the frame's patch features and the
# memory step it matches best (score units).
float32 score
# Calibrated mean score of nominal demonstrations at the matched memory step (score units).
float32 score_mean
# Name of the active threshold rule: cp_fused, cp_space, cp_time, gaussian or global_quantile.
string rule
# What the active rule compares and its threshold for this frame: the rule flags the frame
# when statistic > threshold. The conformal rules (cp_fused, cp_space, cp_time): a
# normalised deviation (calibrated standard deviations; for cp_space the k-th largest patch
# deviation, k from patch_fraction_threshold) against the calibrated band width h.
# gaussian and global_quantile: the score against its bound (score units).
float32 statistic
float32 threshold
# Index of the matched memory step (0 .. T-1) and the task progress it stands for, in [0, 1].
uint32 memory_step
float32 progress
# Fraction of watched (unmasked) patches above their per-patch conformal bound, in [0, 1],
# and the fraction above which cp_space flags the frame.
float32 patch_fraction
float32 patch_fraction_threshold
# Normalised distance of the joint state to the demonstrations' joint state at the matched
# step (standard deviations); NaN when the frame had no joint state within joint_slop_s.
float32 joint_score
# Seconds of camera time since the previously scored frame (header stamp difference).
float32 elapsed_s
# Decision of the active rule, after debouncing.
bool anomaly
# Raw decisions of every rule, for comparison (not debounced).
bool anomaly_cp_fused
bool anomaly_cp_time
bool anomaly_cp_space
bool anomaly_gaussian
bool anomaly_global_quantile
# Seconds from the frame's arrival at the node to the publication of this message.
float32 latency_s
