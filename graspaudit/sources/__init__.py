"""Scene sources that read recordings (MCAP) into Observations, and write them back.

Which registered scene source reads a given file or folder is decided in one place,
:func:`graspaudit.scenes.resolve_source`: each ``SceneSource`` claims what it reads, by content
where it can (the MCAP reader: the file's magic).
"""
