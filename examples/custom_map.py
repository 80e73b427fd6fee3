"""A map of your own: the same task on another ASCII map, as a command-line override.

``env.map`` is a list of rows; ``#`` is a wall, every other character the cell's area, in the
order of ``env.areas`` (here ``a`` and ``b`` rooms, ``h`` the hall the robot starts in).
Hydra's override grammar does not take ``#`` in a bare string, so quote each row; and quote the
whole override for the shell (``#`` starts a comment there, ``[`` is a glob)::

    python -m dbelief.train learner=qmdp method=normal \\
        "env.map=['aa#bb','aa#bb','a###b','hhhhh','hhhhh']" env.areas=abh \\
        env.target=[0,0] env.object=[0,4] eval.episodes=200

A planner (``learner=qmdp``) needs no training, so this runs in seconds (success about 0.99). Every part derived from
the map -- the knowledge P(x|y) etc. (model §4), the transitions, the observation model -- is
derived again; nothing else changes. :func:`main` does the same from Python.
"""

from __future__ import annotations

MAP = ["aa#bb", "aa#bb", "a###b", "hhhhh", "hhhhh"]
OVERRIDES = [
    "env.map=[" + ",".join(f"'{row}'" for row in MAP) + "]", "env.areas=abh", "env.target=[0,0]",
    "env.object=[0,4]",
]


def main(output_dir: str, method: str = "normal", episodes: int = 200) -> dict:
    """Evaluate the QMDP planner on :data:`MAP` with ``method``'s beliefs; returns eval.json's record."""
    from hydra import compose, initialize_config_dir

    from dbelief.cli.train import train
    from dbelief.runtime.paths import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=[
            *OVERRIDES, "learner=qmdp", f"method={method}", f"output_dir={output_dir}",
            f"eval.episodes={episodes}", f"eval.num_envs={episodes}", "train.progress=false",
        ])
    return train(cfg)


if __name__ == "__main__":
    import sys

    print(main(sys.argv[1] if len(sys.argv) > 1 else "outputs/custom_map"))
