# Pictures of beliefs: `python -m dbelief.render` (a PNG grid and an animated GIF of one episode).
# Every key of conf/config.yaml applies (env.*, learner=..., knowledge, ...); with render.run the
# run's own config.yaml is used instead, and only render.* (and hydra.*) come from here.
defaults:
  - config
  - _self_

render:
  run: null              # a run dir of `python -m dbelief.train`: roll out its policy from checkpoint.pt
  policy: auto           # auto | run | learner | shortest_path (auto: run if render.run, learner for a planner such as learner=qmdp, else shortest_path)
  methods: null          # beliefs side by side, each "method" or "filter/method"; null: the run's method, or [normal, proposed]
  seed: null             # env seed of the episode; null: seed + eval.seed_offset (an evaluation seed)
  steps: 80              # at most this many steps (the episode may end before)
  strip_frames: 8        # steps in the PNG grid, spread over the episode (one row a step; the GIF has them all)
  ms_per_frame: 300      # GIF frame duration
  dpi: 100               # resolution of each frame: 440 px a method, at most 1,600 px wide
  out_dir: null          # null: Hydra's run dir (outputs/render/...)

hydra:
  run:
    dir: outputs/render/${now:%Y-%m-%d_%H-%M-%S}
