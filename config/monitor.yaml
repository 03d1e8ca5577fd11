# Parameters of the fidel monitor node:
#   monitor --ros-args --params-file config/monitor.yaml -p memory:=/path/to/memory \
#     -r image:=/camera/image_raw -r joint_states:=/joint_states
# Parameters marked (runtime) can be changed while the node runs (ros2 param set fidel ...).
# `/**` applies the file to the node under any namespace and name (a monitor per robot,
# each in its namespace; several cameras are one monitor, with image_topics).
/**:
  ros__parameters:
    # Memory file built by `fidel build-memory` (required; no default).
    memory: ''
    # cp_fused (CP on visual and joint deviation), cp_space (CP time+space), cp_time,
    # gaussian or global_quantile
    threshold_rule: cp_fused
    # also decide the other rules on every frame and set their raw anomaly_<rule> flags on
    # ~/score, to compare them (false: only the active rule is decided, the other flags
    # stay false)
    compare_rules: false
    # (runtime) CP-space: fraction of watched patches above their bound that makes a frame
    # anomalous, in [0, 1); -1 keeps the fraction the memory was calibrated with
    patch_fraction: -1.0
    # optional PNG mask (camera size, white = watched); it must be the mask the memory was
    # calibrated with (fidel build-memory --mask), anything else is refused
    mask: ''
    # filter (the one search fidel build-memory calibrates); '' = the search the memory
    # was calibrated with (another one is refused)
    search: ''
    # cpu, cuda, cuda:N or auto (auto: CUDA when present, else the CPU; an explicit cuda
    # without a GPU is refused)
    device: auto
    # CPU threads for torch (>= 1); 1 is fastest on small shared machines
    torch_threads: 1
    # optional local weights for the memory's encoder ('' = the packaged ones)
    encoder_weights: ''
    # (runtime) task told to the VLM; '' uses the task stored in the memory
    task_description: ''
    # (runtime) anomalous frames in a row before the anomaly flag is raised
    debounce: 1
    heatmap:
      # (runtime) publish ~/heatmap, every n-th scored frame
      enabled: true
      every_n: 1
    # several cameras: one image topic per camera of the memory, comma-separated, each
    # TOPIC or NAME=TOPIC, e.g. "fixed=/camera/image_raw,wrist=/wrist/image_raw/compressed"
    # ('': one camera on image, as remapped)
    image_topics: ''
    # raw (sensor_msgs/Image on image) or compressed (sensor_msgs/CompressedImage on
    # <image>/compressed, image_transport's naming)
    image_transport: raw
    # history depth of each camera subscription (only the newest frame (set) is scored)
    qos_depth: 1
    # joint state topics, comma-separated, where drivers publish on several (an arm's and a
    # gripper's; merged joint by joint); '': one topic, joint_states (remap it)
    joint_topics: ''
    # pair each frame with the joint state nearest in stamp within this many seconds
    joint_slop_s: 0.05
    # several cameras: score a frame set when every camera has a frame within this many
    # seconds of the first camera's frame (the rest counted)
    frame_slop_s: 0.02
    # start a new episode (temporal alignment) after this many seconds without frames
    # (0: never); it never clears a latched failure, only ~/reset does
    idle_reset_s: 0.0
    # while active, no frame scored for this many seconds (none came, or each was bad or
    # failed to score) latches a failure (the robot is stopped until ~/reset); 0: off. Set
    # it above the longest pause of the camera.
    input_timeout_s: 0.0
    # ~/failure is re-published this often (steady clock): the stop bridge's heartbeat
    heartbeat_period_s: 0.5
    # keeps a latched failure across a crash or kill of the monitor: written when it
    # latches, removed by ~/reset and by a deliberate stop (Ctrl-C, SIGTERM), read at
    # start-up (a monitor respawned after a crash says failure until ~/reset).
    # auto: $ROS_HOME/fidel/domain_<ROS_DOMAIN_ID>/<node name>.failure_latch.json; '': off
    failure_latch_file: auto
    vlm:
      # none (every anomaly is a failure), openai, transformers, fixed (tests)
      backend: none
      # openai: server base URL (with or without /v1); '' = http://localhost:8000/v1
      url: ''
      # openai: served model name; transformers: local directory or cached hub id
      model: ''
      # seconds one judgement may take
      timeout: 10.0
      # verdict on VLM error, timeout or unparseable answer: failure or benign
      on_error: failure
      max_new_tokens: 128
      device: cpu
      api_key_env: OPENAI_API_KEY
      # anomalous frames in a row before the VLM is asked; seconds between calls
      min_consecutive: 1
      cooldown: 5.0
      # openai: structured output: auto (the answer's JSON schema, dropped if refused),
      # json_schema, json_object or none
      response_format: auto
      # camera frames up to the current one sent as a clip (1: the current frame only)
      clip_frames: 1
      fixed_verdict: failure
      fixed_delay: 0.0
