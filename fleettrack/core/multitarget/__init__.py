"""Many targets: detections without identity, tracks with fleet-wide ids.

Pure, as the rest of the core: time is an argument. `types` holds the nouns
that pass between the world, a follower's tracker and the fusion of tracks.
"""
