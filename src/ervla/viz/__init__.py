"""Showing episodes to a reader: `pictures` (captions, legends, sheets, one colour per object) and `view`
(`ervla view`: the self-contained HTML page of a dataset's frames, actions and CoT). They know data and
annotations, no policy; the overlays drawn on frames are `ervla.annotate.viz`'s. Importing the package
imports neither module."""
