"""Appearance encoder Gamma: frozen image features lifted to 3D points (paper Sec. 3).

Gamma gives every point of the target ``T`` and of the query ``Q`` a G-dimensional appearance
descriptor taken from a frozen image model (a *backend*):

* target side, :func:`target_features` (:mod:`.target`): the backend runs on a square crop of the RGB
  image centred on the mask barycentre; each point of ``T`` takes the feature at its pixel (bilinear);
* query side, :func:`query_features` (:mod:`.query`): the object model is rendered from many
  viewpoints (once per object, cached on disk by :mod:`.cache`), the backend runs on every rendering,
  each rendered pixel's feature goes to the query point nearest to the surface point it sees, and the
  features are averaged per point over all pixels of all views;
* :class:`PCAProjector` (:mod:`.pca`) reduces G to F = 64 with a basis fitted on the query features
  only and applied to ``S^Q`` and every ``S^T``.

Backends follow :class:`AppearanceBackend` (:mod:`.backend`) and are built from spec strings by
:func:`make_backend` (:mod:`.registry`, which lists the built-in ones); their feature maps and the
pixel / feature-cell convention are in :mod:`.dense`.  This package re-exports the public names.
"""

from __future__ import annotations

from flose.features.appearance.backend import AppearanceBackend, BaseBackend
from flose.features.appearance.dense import DenseFeatures, bilinear_weights, sample_features
from flose.features.appearance.pca import PCAProjector
from flose.features.appearance.query import QueryFeatures, ViewSettings, query_features, query_views
from flose.features.appearance.registry import available_backends, make_backend, parse_spec, register_backend
from flose.features.appearance.target import CropBox, crop_box, crop_image, image_to_crop, target_features

__all__ = [
    "AppearanceBackend",
    "BaseBackend",
    "CropBox",
    "DenseFeatures",
    "PCAProjector",
    "QueryFeatures",
    "ViewSettings",
    "available_backends",
    "bilinear_weights",
    "crop_box",
    "crop_image",
    "image_to_crop",
    "make_backend",
    "parse_spec",
    "query_features",
    "query_views",
    "register_backend",
    "sample_features",
    "target_features",
]
