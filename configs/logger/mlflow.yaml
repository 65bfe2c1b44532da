# torchrl MLFlowLogger (`pip install -e ".[distributed]"`): metrics per iteration, the resolved
# config as params, checkpoint / summary / PNGs as artifacts. Read back with
#   mlflow.set_tracking_uri("sqlite:///<run dir>/mlflow.db"); mlflow.search_runs(experiment_names=["kernel_rl"])
name: mlflow
