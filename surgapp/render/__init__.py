"""VTK rendering of surgapp scenes (no Qt): the AR camera view, scene actors, offscreen EGL output."""
