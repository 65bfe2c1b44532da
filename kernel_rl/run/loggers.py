"""The ``logger`` group's options: one class each, registered under its name.

``LOGGERS.get(cfg.logger.name).make(cfg, run_dir)`` gives the run's torchrl ``Logger``, with the
resolved config logged as its params; ``close`` ends its run. An option that needs a package not
installed is refused at validation, naming the extra that brings it (``requires``). A new logger
is one subclass here (or anywhere, registered under its import path) plus one YAML file.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any, ClassVar

from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers import CSVLogger, Logger

from kernel_rl.registry import Registry

__all__ = ["LOGGERS", "LoggerFactory", "flat_config"]

#: the ``logger`` group's options by name
LOGGERS: Registry[LoggerFactory] = Registry("logger", package=__package__)


class LoggerFactory:
    """One ``logger`` option: ``make`` builds it for a run directory, ``close`` ends its run."""

    name: ClassVar[str]
    #: (module, extra): the package the option imports and the pip extra that installs it
    requires: ClassVar[tuple[str, str] | None] = None

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        LOGGERS.add(cls)

    @classmethod
    def make(cls, cfg: DictConfig, run_dir: Path) -> Logger:
        logger = cls.create(cfg, run_dir)
        logger.log_hparams(flat_config(cfg))
        return logger

    @classmethod
    def create(cls, cfg: DictConfig, run_dir: Path) -> Logger:
        raise NotImplementedError

    @classmethod
    def close(cls, logger: Logger, artifacts: list[Path]) -> None:
        """End the logger's run; ``artifacts`` are the run's files (those that exist)."""

    @classmethod
    def discard(cls, logger: Logger) -> None:
        """Let go of the logger after a storage fault: its open files closed, what they could
        not write dropped (a full disk would fail it again at exit, as a raw ``OSError``)."""
        for file in getattr(logger.experiment, "files", {}).values():
            with contextlib.suppress(OSError):
                file.close()


class CSV(LoggerFactory):
    """torchrl's ``CSVLogger`` under ``<run dir>/logs``."""

    name = "csv"

    @classmethod
    def create(cls, cfg: DictConfig, run_dir: Path) -> Logger:
        return CSVLogger("logs", log_dir=str(run_dir))


class TensorBoard(LoggerFactory):
    """torchrl's ``TensorboardLogger`` under ``<run dir>/logs``."""

    name = "tensorboard"
    requires = ("tensorboard", "tensorboard")

    @classmethod
    def create(cls, cfg: DictConfig, run_dir: Path) -> Logger:
        from torchrl.record.loggers import TensorboardLogger

        return TensorboardLogger("logs", log_dir=str(run_dir))


class MLflow(LoggerFactory):
    """torchrl's ``MLFlowLogger`` in the experiment ``logger.experiment`` of the store
    ``logger.tracking_uri`` (by default ``sqlite:///<run dir>/mlflow.db``, its artifacts beside
    it); ``close`` logs the run's files as artifacts and marks the run finished."""

    name = "mlflow"
    requires = ("mlflow", "distributed")

    @classmethod
    def create(cls, cfg: DictConfig, run_dir: Path) -> Logger:
        from torchrl.record.loggers.mlflow import MLFlowLogger

        uri, artifacts = cfg.logger.tracking_uri, None
        if uri is None:  # a store of the run's own, its artifacts beside it
            uri = f"sqlite:///{(run_dir / 'mlflow.db').resolve()}"
            artifacts = (run_dir / "mlartifacts").resolve().as_uri()
        return MLFlowLogger(cfg.logger.experiment, uri, artifact_location=artifacts)

    @classmethod
    def close(cls, logger: Logger, artifacts: list[Path]) -> None:
        import mlflow

        for path in artifacts:
            if path.is_file():
                mlflow.log_artifact(str(path))
        mlflow.end_run()


def flat_config(cfg: DictConfig) -> dict[str, str]:
    """The resolved config as ``{"algorithm.gamma": "0.98", ...}`` (lists as their repr)."""
    flat: dict[str, str] = {}

    def visit(node: Any, prefix: str) -> None:
        if isinstance(node, dict) and node:
            for k, v in node.items():
                visit(v, f"{prefix}{k}.")
        else:
            flat[prefix[:-1]] = str(node)

    visit(OmegaConf.to_container(cfg, resolve=True), "")
    return flat
