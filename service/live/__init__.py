"""The live side of the service: once per ``live_period_s`` every live vehicle of the bridge is
re-forecast and the forecasts are checked for conflicts, with the alert levels tracked from cycle to
cycle.

:mod:`service.live.cycle` is the cycle (:class:`~service.live.cycle.LiveCycle`, its result
:class:`~service.live.cycle.CycleResult`); its stages are :mod:`service.live.forecasts` (every
vehicle's forecast, each vehicle isolated from the others) and :mod:`service.live.conflicts`
(conflicts among one cycle's vehicles); :mod:`service.live.checks` says which values of a live
vehicle can be trusted, :mod:`service.live.plans` holds the declared plans.
"""
