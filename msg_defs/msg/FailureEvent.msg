# Published on ~/events each time the semantic filter judges an anomalous frame (and, with
# no VLM configured, each anomaly that latched a failure).

uint8 VERDICT_UNKNOWN=0
uint8 VERDICT_FAILURE=1
uint8 VERDICT_BENIGN=2

# Stamp and frame_id of the camera frame that was judged.
std_msgs/Header header
# One of the VERDICT_* constants.
uint8 verdict
# False when the verdict comes from the error policy (VLM error, timeout or unparseable answer).
bool ok
# Anomaly score D_A of the judged frame (score units, see AnomalyScore.score).
float32 score
# Matched memory step of the judged frame.
uint32 memory_step
# The model's short explanation of its verdict (or the policy's reason).
string explanation
# What the model saw differ from the reference, described before its verdict (object,
# where, how); empty when the model gave none or the error policy applied.
string difference
# Which semantic filter produced the verdict: none, openai, transformers, ...
string backend
# Why the error policy was applied; empty when ok is true.
string error
# Seconds the semantic filter took to answer.
float32 vlm_latency_s
# The images the semantic filter saw, JPEG (format "jpeg"): the current frame, the expert
# reference frame at memory_step, and the heatmap overlaid on the current frame.
sensor_msgs/CompressedImage current_image
sensor_msgs/CompressedImage reference_image
sensor_msgs/CompressedImage heatmap_image
