"""GeoJSON answers (RFC 7946, ``application/geo+json``): what the routes document for them, and the
response that carries one."""

from __future__ import annotations

from typing import Any

import orjson
from fastapi import Response

from service.schemas.responses import error_responses
from service.utm.geojson import GEOJSON_MEDIA_TYPE

_FEATURE = {
    "type": "object",
    "required": ["type", "geometry", "properties"],
    "properties": {"type": {"type": "string", "enum": ["Feature"]}, "geometry": {"type": "object"}, "properties": {"type": "object"}},
}
FEATURE_COLLECTION_SCHEMA = {
    "type": "object",
    "required": ["type", "features"],
    "properties": {"type": {"type": "string", "enum": ["FeatureCollection"]}, "features": {"type": "array", "items": _FEATURE}},
}
# 200 in GeoJSON too (format=geojson or Accept: application/geo+json); 409: ENU positions and no geodetic reference to place them
GEOJSON_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "JSON, or with format=geojson (or Accept: application/geo+json) an RFC 7946 FeatureCollection",
        "content": {GEOJSON_MEDIA_TYPE: {"schema": FEATURE_COLLECTION_SCHEMA}},
    },
    **error_responses(409),
}


def geojson_response(collection: dict[str, Any]) -> Response:
    return Response(orjson.dumps(collection), media_type=GEOJSON_MEDIA_TYPE)
