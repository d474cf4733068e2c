"""checkpoints/ablations/full-200.pt: the full model's denoiser at step 200, the reference the
200-step ablations are compared with (a copy taken during the shipped run's first stages)."""

from model.recipe import Recipe, Stage
from recipes.s2fusion import PAPER_TRAINING, TRAINING_SAMPLER

RECIPE = Recipe(
    name="full_200",
    checkpoint="ablations/full-200.pt",
    preset="realtime",
    start=("model.baseline.n_layers=3", *PAPER_TRAINING, *TRAINING_SAMPLER),
    stages=(Stage("pae", 1000), Stage("prior", 1500), Stage("denoiser", 200)),
)
