# doe_ros node parameters (ROS 2 parameter-file format). Use with
#   bringup --ros-args --params-file config/doe_ros.yaml          (all three nodes, one shared model)
#   planner --ros-args --params-file config/doe_ros.yaml -p plan_horizon:=4
# `-p name:=value` on the command line wins over this file's `/**` section (a node-named section, e.g.
# `planner:`, would win over `-p`, so everything lives under `/**`; a node ignores parameters it does not
# declare). Topic names are relative: a namespace and `-r old:=new` remapping apply. Read-only parameters
# (model, topics, history) are fixed at start-up.
/**:
  ros__parameters:
    model_path: ""                 # "" = the built-in model (share/doe_ros/models/doe_builtin)
    device: cpu                    # cpu | cuda | cuda:N | mps
    dtype: auto                    # auto | float32 | bfloat16 | float16
    prefill_dtype: auto            # auto (bf16 matmuls in prefills on CPUs with native bf16, else int8 on AVX2) | weights (exact) | bfloat16 | int8
    decode_weights: auto           # auto (int8 weight copies in decoding passes, < 8 tokens, where prefills run in bf16) | weights | int8
    history_frames: 5              # 1..16 frames of context (the model keeps at most its own number)
    history_period: 0.5            # s between history frames (the model's 2 Hz frame period)
    plan_reasoning: true           # plan via description + action in words (Doe-1); false = from the image
    num_threads: 0                 # torch CPU threads, 0 = one per core for a node alone, one less for bringup
    image_topic: camera/front/image_raw   # + camera/front/image_raw/compressed (image_transport)
    odom_topic: odom
    max_rate: 0.0                  # Hz, 0 = every frame the model can keep up with
    fresh_frame_wait: 0.05         # s; wait for the next frame rather than run on a stale one (0 = off)
    diagnostic_updater:
      period: 1.0                  # s between /diagnostics messages
    # Decoding defaults come from the checkpoint (config.json "sampling"); set any of these to override:
    # text.temperature / text.top_k / text.draft (descriptions), answer.temperature / answer.top_k /
    # answer.frames (perception: the newest frames an answer sees),
    # action.temperature / action.top_k (the action in words of a reasoned plan: planner, predictor),
    # image.temperature / image.top_k / image.cfg_scale / image.frames (predictor: the newest frames imagination
    # sees) / image.sliding (every imagined frame, not only the first, after the newest image.frames frames) /
    # image.keep_bias (predictor: persistence prior on the newest frame's code at each cell, 0 = off) /
    # image.draft (predictor, unguided: each cell's code drafted from the newest frame, the same frames),
    # plan.top_p (planner: the nucleus mass of each plan value's mean) / plan.draft (planner: waypoint 1 guessed
    # from the last plan, the same plan).

    # perception
    description_topic: doe/description
    question_topic: doe/question
    answer_topic: doe/answer

    # planner
    plan_topic: doe/plan
    markers_topic: doe/plan_markers
    plan_horizon: 6                # waypoints, 0.5 s apart
    base_frame_id: base_link

    # predictor
    imagined_topic: doe/imagined/image
    horizon: 2                     # imagined frames per prediction, 0.5 s apart
    every_n: 1                     # predict on every n-th camera frame
    camera_frame_id: ""            # "" = the input image's frame id
