"""checkpoints/ablations/no-scene-200.pt: the denoiser without the scene, 200 steps, on the full
model's PAE and prior (copied from the shipped run after its prior)."""

from model.recipe import InitFrom, Recipe, Stage
from recipes.s2fusion import PAPER_TRAINING, TRAINING_SAMPLER

RECIPE = Recipe(
    name="no_scene_200",
    checkpoint="ablations/no-scene-200.pt",
    preset="realtime",
    start=(
        "model.name=realtime-no-scene",
        "model.use_scene=false",
        *PAPER_TRAINING,
        *TRAINING_SAMPLER,
    ),
    stages=(Stage("denoiser", 200),),
    init_from=InitFrom("s2fusion", stages=2, parts=("pae", "prior")),
)
