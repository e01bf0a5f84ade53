"""The physics and the control laws, one equation per function (../shared/MODEL.md).

Nothing here knows about files, specs or the engine's batching: parameters
(:mod:`.params`), LuGre friction (:mod:`.friction`), the truth plant and its
integrator (:mod:`.plant`), the backstepping design model (:mod:`.design_model`),
sensors, references, scenarios, noise, metrics and the three controllers.
"""
