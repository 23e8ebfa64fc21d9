"""Live viewer on viser: `ngp view RUN` or `ngp train ... --view` (see app.py).

app.py builds it; worker.py renders every client's camera (render.py, in bands under the step
lock, lock.py); camera.py checks and converts the browser's cameras; scene_objects.py shows the
training cameras, scene box and sparse points; controls.py the render settings and training panel;
editor.py / keyframes.py the camera-path editor; guard.py what the server accepts.
"""
