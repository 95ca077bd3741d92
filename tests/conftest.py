"""Shared fixtures: the paper humanoid's model and controller parameters."""

from __future__ import annotations

import os

import pytest
from hypothesis import settings

from robot_runtime.control.params import ControllerParams, load_params
from robot_runtime.description import RobotDescription, load_description
from robot_runtime.model.sagittal import SagittalModel

# CI runs the property tests derandomized (the same examples on every run, still hundreds of
# them); a developer's run draws new ones each time.
settings.register_profile("ci", derandomize=True, deadline=None)
if os.environ.get("CI"):
    settings.load_profile("ci")


@pytest.fixture(scope="session")
def paper_description() -> RobotDescription:
    return load_description("paper_humanoid")


@pytest.fixture(scope="session")
def paper_model(paper_description: RobotDescription) -> SagittalModel:
    return SagittalModel.from_description(paper_description)


@pytest.fixture(scope="session")
def paper_params() -> ControllerParams:
    return load_params("paper_table2")
