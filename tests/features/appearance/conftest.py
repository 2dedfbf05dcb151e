"""Fixtures of the appearance tests: a coloured cube, points on its surface, and its renderer."""

import pytest

from flose.geometry.render import Renderer
from tests.helpers.appearance_objects import coloured_cube, surface_points


@pytest.fixture(scope="module")
def cube():
    return coloured_cube()


@pytest.fixture(scope="module")
def cube_points(cube):
    return surface_points(cube, 600)


@pytest.fixture(scope="module")
def renderer(cube):
    return Renderer([cube])
