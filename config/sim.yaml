# Parameters of the sim node (selfmon_ros/sim_node.py), read once at start:
#   ros2 run selfmon_ros sim --ros-args --params-file config/sim.yaml
# Any entry can be overridden after the file, e.g. `-p split:=val_seen -p max_episodes:=10`.
sim:
  ros__parameters:
    # Dataset by directory and split: <dataset_dir>/connectivity/, <dataset_dir>/R2R_<split>.json
    # and <dataset_dir>/features.tsv. Empty dataset_dir = the embedded synthetic benchmark
    # ($SELFMON_DATA_DIR, else ~/.cache/selfmon_ros/synthetic; `python -m graph_sim generate`).
    dataset_dir: ""
    split: val_unseen
    # Or any R2R-format dataset by path (each overrides its part of the above); files named
    # by path never pick up the default dataset's features.tsv.
    connectivity_dir: ""
    features_file: ""
    # episodes_files: ["/data/R2R/R2R_val_seen.json"]

    # Where view features come from (graph_sim.features): "" or tsv = features_file, else
    # <dataset_dir>/features.tsv; synthetic = the embedded world's features.tsv; geometry
    # (D = 18, /observation rows F = 146) or orientation (D = 0, F = 128) = computed at start
    # from the connectivity graphs, no image features needed (leave features_file empty).
    # E.g. real R2R graphs and episodes without ResNet features:
    #   -p connectivity_dir:=/data/R2R/connectivity -p episodes_files:="['/data/R2R/R2R_val_seen.json']"
    #   -p feature_source:=geometry
    feature_source: ""

    # Which episodes: a list of instr_ids (in the order to run them); left out or [] = all.
    episodes: []
    max_episodes: 0        # at most this many of the selected episodes; 0 = all

    max_steps: 20          # moves per episode, then status max_steps (R2R's usual limit)
    step_timeout: 5.0      # seconds the agent has per step, then status timeout
    start_delay: 0.5       # seconds after start before the first episode
    feature_dim: 0         # expected values per view D of the feature source; 0 = whatever it gives
    exit_when_done: false  # exit after the last episode (true) or stay idle for free episodes
    wait_for_agent: true   # start episodes only while an agent is connected
    max_instruction_characters: 5000  # a longer /instruction is refused before any work
    feature_check_limit: 20000        # decode every feature line of the selected scans at start up to this many panoramas
