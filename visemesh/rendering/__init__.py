"""Rendering: headless OpenGL (`gl`), blending (`blend`), the camera's framing (`framing`), the
scene (`scene`), frames (`frames`), video (`video`), glTF (`gltf`), plots (`plots`) and the
contact sheet (`contact_sheet`)."""
