# Defaults of the hapfi_planner node, installed with the package; from any folder:
#   ros2 run hapfi_ros planner --ros-args --params-file $(ros2 pkg prefix --share hapfi_ros)/config/planner.yaml
# (launch/planner.launch.py loads it by default). They apply in any namespace (a plain `hapfi_planner:`
# key would not reach /robot1/hapfi_planner).
/**/hapfi_planner:
  ros__parameters:
    autostart: true              # configure and activate at start-up; false: wait for `ros2 lifecycle set`
    checkpoint: ""               # checkpoint folder or shipped name (hapfi-lang, ...); "" = hapfi-full
    device: "cpu"                # torch device: cpu, cuda, cuda:0, ...
    threads: 1                   # CPU threads for inference (torch's or ONNX Runtime's); 0 = one per core
    engine: "torch"              # torch, or onnxruntime (CPU, needs no torch; runs the graphs hapfi export wrote)
    history_length: 0            # l, the number of past steps averaged; 0 = the checkpoint's own
    trigger: "executed"          # executed: plan after each hapfi/executed report; frame: on every new frame
    sync_slop_s: 0.02            # image and detections pair when their stamps differ by at most this
    detections_required: true    # false: a frame whose detections have not come sync_slop_s after it is
                                 # planned from without boxes (a camera without a detector)
    frame_timeout_s: 2.0         # wait this long for a suitable frame, then plan from the newest (stale_frame)
    score_threshold: 0.0         # detections scored below this are ignored (the shipped models saw every box)
    # Camera QoS: reliable, because best effort loses large frames: of 50 single bgr8 640x480 frames (920 KB)
    # sent across processes with Fast DDS (as installed), a best-effort subscription got 11 from a reliable
    # publisher and 6 from a best-effort one; a reliable subscription got all 50 (docs/debug_image.md). A camera
    # driver that publishes best effort (sensor data QoS) needs best_effort: the planner logs the incompatible
    # QoS, naming this parameter.
    image_reliability: "reliable"          # reliable or best_effort (must be compatible with the camera)
    detections_format: "json"    # json (std_msgs/String) or vision_msgs (vision_msgs/Detection2DArray)
    detections_reliability: "reliable"     # reliable or best_effort (must be compatible with the detector)
    # label_map: ["0=Apple", "tv=Television"]  # detector labels or class ids -> object names (JSON and
                                               # vision_msgs); unset: the labels are object names
    instruction_durability: "transient_local"  # transient_local or volatile (volatile to hear plain publishers)
