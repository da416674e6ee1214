"""Blender Cycles in: convert Cycles' multilayer EXRs to a fovden sequence, and render .blend files.

* :mod:`fovden.blender.cycles`: ``fovden import cycles`` (Cycles pass names and conventions ->
  ``docs/sequence-format.md``), the camera JSON (``docs/blender.md``).
* :mod:`fovden.blender.render`: ``fovden render --blend``: finds a Python with ``bpy`` and runs
  :mod:`fovden.blender.worker` in it (a script that imports only ``bpy``: Blender's numpy < 2
  and fovden's torch stay in separate interpreters), then converts with the code above.
"""
