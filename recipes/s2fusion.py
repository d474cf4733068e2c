"""checkpoints/s2fusion.pt: the shipped S²Fusion (docs/training.md, "What was trained").

The run began on the realtime sizes with the paper's training; each later stage wrote its
settings into the run's config before it resumed. During training the sampler section was the
one the denoiser's prior-input windows were drawn with (τ = 1, phase guidance on); the shipped
sampling (τ = 0, penetration guidance only) was written into the file afterwards.
"""

from model.recipe import Recipe, Stage

PAPER_TRAINING = (
    "train.t_focus=0",
    "train.t_focus_max=200",
    "train.prior_input=0",
    "train.cold_start=0",
    "train.cooldown=0",
)
TRAINING_SAMPLER = ("sampler.temperature=1", "sampler.guidance.phase=true")

RECIPE = Recipe(
    name="s2fusion",
    checkpoint="s2fusion.pt",
    preset="realtime",
    # The baseline section is not read by S²Fusion: it holds what the preset had then.
    start=("model.baseline.n_layers=3", *PAPER_TRAINING, *TRAINING_SAMPLER),
    stages=(
        Stage("pae", 1000),
        Stage("prior", 1500),
        Stage("denoiser", 600),
        # Half of the timesteps from [0, 100], near the sampler's jump-start.
        Stage("denoiser", 1100, ("train.t_focus=0.5", "train.t_focus_max=100")),
        Stage("denoiser", 1600),
        # Half of the windows start from the prior's own sample.
        Stage("denoiser", 2400, ("train.prior_input=0.5",)),
        # A quarter, then half, of the windows as a stream's cold start; then the cool-down.
        Stage("denoiser", 3000, ("train.cold_start=0.25",), snapshot_every=100),
        Stage("denoiser", 3600, ("train.cold_start=0.5", "train.cooldown=600"), snapshot_every=100),
    ),
    final=("sampler.temperature=0", "sampler.guidance.phase=false"),
)
