"""checkpoints/baseline.pt: the regression baseline the model card compares with.

It got the denoiser's 3600 steps and its cold-start and cool-down stages. Its sampler section is
what the preset had when it was trained; a regressor samples none of it but the stride and the
hand and foot alignment.
"""

from model.recipe import Recipe, Stage
from recipes.s2fusion import PAPER_TRAINING

RECIPE = Recipe(
    name="baseline",
    checkpoint="baseline.pt",
    preset="realtime",
    start=(
        *PAPER_TRAINING,
        "sampler.steps=2",
        "sampler.t_start=200",
        "sampler.noise_init=true",
        "sampler.temperature=1",
        "sampler.guidance.phase=true",
    ),
    stages=(
        Stage("baseline", 700),
        Stage("baseline", 1100),
        Stage("baseline", 1600),
        Stage("baseline", 2400),
        Stage("baseline", 3000, ("train.cold_start=0.25",)),
        Stage("baseline", 3600, ("train.cold_start=0.5", "train.cooldown=600"), snapshot_every=100),
    ),
)
