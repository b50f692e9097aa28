"""CONTRACT ONLY — to be implemented (see issue 2 section 3).  The shared frame/transform registry.

Public names: FrameRegistry, EdgeInfo, FrameError, NoPathError, ExtrapolationError, StaleTransformError.
FrameRegistry(history=10.0, clock=time.monotonic)
  .set(parent, child, T, *, stamp=None, static=False, source="", meta=None)
  .lookup(target, source, *, stamp=None, max_age=None) -> np.ndarray (4x4 float64, a fresh read-only copy)
  .can_lookup(target, source, *, stamp=None, max_age=None) -> bool
  .frames() -> list[str]; .edges() -> list[EdgeInfo]; .path(target, source) -> list[str]
  .subscribe(fn(EdgeInfo, T)) -> unsubscribe callable
  .save(path, *, overwrite=False, note="") ; FrameRegistry.load(path) -> FrameRegistry
"""
