"""The roundabout and intersection scenarios on the lane graph."""
