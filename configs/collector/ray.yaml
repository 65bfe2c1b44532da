# torchrl RayCollector (`pip install -e ".[distributed]"`): num_workers remote collectors, each
# with env.batch_size env copies, their batches stacked. A local Ray instance by default; set
# ray_address (e.g. auto, or ray://host:10001) to use a running cluster instead.
# What differs from collector=sync: the env copies are still reseeded from (seed, iteration), but
# each worker draws actions from its own torch RNG, so batches (and a resumed run) are not
# bit-exact repeats; a resumed run does start from the checkpoint's policy on every worker.
name: ray
