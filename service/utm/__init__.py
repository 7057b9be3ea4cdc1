"""Speaking UTM: the service's geodetic reference at the API edge (:mod:`service.utm.reference`),
ASTM F3548 operational intents drawn from forecasts, conformance monitoring, the F3411 Remote ID
view and GeoJSON. The conversions themselves live in :mod:`sim.frames`."""
