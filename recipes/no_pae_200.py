"""checkpoints/ablations/no-pae-200.pt: no periodic features, 200 steps. The prior's condition
changes without them, so the prior is retrained too (200 steps)."""

from model.recipe import Recipe, Stage
from recipes.s2fusion import PAPER_TRAINING, TRAINING_SAMPLER

RECIPE = Recipe(
    name="no_pae_200",
    checkpoint="ablations/no-pae-200.pt",
    preset="realtime",
    start=(
        "model.name=realtime-no-pae",
        "model.use_pae=false",
        "train.steps_denoiser=700",
        "train.steps_baseline=700",
        *PAPER_TRAINING,
        *TRAINING_SAMPLER,
    ),
    stages=(Stage("prior", 200), Stage("denoiser", 200)),
)
