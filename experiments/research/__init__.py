"""Research and measurement tools beside the pipeline: the seeded study, the speed benchmark,
speed against error, mixed precision, training rates, profiles, parameter counts, batching.
They import the pipeline (`experiments.*`); the pipeline never imports them."""
