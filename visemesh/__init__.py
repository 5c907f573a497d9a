"""visemesh's domain libraries, by area: functions on arrays that the stages call.

devices       the range finder's serial protocol and the port lock
geometry      meshes, scans and their files, point-cloud cleanup, the rasteriser, the UV atlas
registration  the generic face and its regions, rigid starts, non-rigid ICP, lips, jaw, the
              mouth interior, fit reports
texture       images, photos, the colour chart and correction, the camera model, baking,
              the pooled teeth
speech        audio, phone sets, eSpeak NG, label files, voice activity, recognition and
              alignment, viseme inventories, the timeline and mouth cues
rendering     OpenGL, blending, framing, frames, video, glTF, plots, the contact sheet

`artefacts` reads and writes what stages hand each other; `formats` holds the file formats and
array aliases. Nothing here imports `stages` or `studio` (docs/design.md, tests/test_layout.py).
"""
