"""Sequential localisation (issue 21): a camera moving through the city, localised frame after frame with a filter
on the graph, predicted with odometry and compass and updated with each frame's vision.

    from peng_geo.sequential import Frame, TrackerOptions, read_sequence
    for fix in PEnG("runs/demo").track(read_sequence("drive/", "drive/odometry.csv").frames, TrackerOptions()):
        print(fix.tracking, fix.lat, fix.lon, fix.horizontal_sigma_m)

Modules: :mod:`~peng_geo.sequential.filter` (the particle filter, no image code), :mod:`~peng_geo.sequential.tracker`
(when to run which vision, lost and found), :mod:`~peng_geo.sequential.frames` (a sequence folder and its odometry
CSV), :mod:`~peng_geo.sequential.geojson` (the track, per-frame points and their ellipses).

Why a particle filter on the edges and not an HMM over edge x position bins
---------------------------------------------------------------------------
* **Resolution.** Stage 2's fixes are often centimetre-precise, their covariances a few centimetres to a metre. An
  HMM needs bins finer than the fix to use it (a 1 m bin throws away what a 5 cm fix says, and the quantisation alone
  is a 0.29 m sigma), and then every metre of every road is tens of states: a city of 100 km of roads is millions of
  states, most of them never near the camera. Particles put the resolution where the belief is, continuous along
  the edge and across it (the lateral offset an HMM over centreline bins has no room for).
* **Junctions are multimodal.** At a junction the belief splits into one hypothesis per branch until the compass,
  the odometry's yaw change or a fix tells them apart. Particles split naturally (each continues on a branch drawn
  at random) and the wrong branches lose their weight within a frame or two; an HMM can do this too, but only with a
  transition matrix over bins across every junction.
* **Cost.** Prediction and update are O(particles) (500 by default: about a millisecond of numpy per frame, far
  below one stage-2 call), independent of the city's size; an HMM's forward step is O(states x fan-out) over the
  whole city, or needs a beam that makes it a particle filter in all but name.

The sensor-resetting step
-------------------------
A precise fix against particles metres apart would leave a handful of particles with all the weight (and each of
them off by their spacing). So after an accepted fix (:meth:`GraphParticleFilter.update_fix`) the particles are first
weighted by the fix's likelihood (which edge, which branch), then the whole set is *redrawn* from the Kalman product
of the prediction's moments with the fix, each draw placed on the edge of an ancestor drawn by weight (its travel
direction and heading offset kept; past the end of that edge, on a branch at that junction chosen by the compass).
The reported covariance of a fixed frame is that of the fused Gaussian; between fixes it is the particles'.
"""
from peng_geo.localise.uncertainty import chi2_2_quantile
from peng_geo.sequential.filter import Estimate, FixUpdate, GraphParticleFilter, TrackerOptions
from peng_geo.sequential.frames import Frame, Sequence, read_sequence
from peng_geo.sequential.tracker import Tracker

__all__ = ["Frame", "Sequence", "read_sequence", "Tracker", "TrackerOptions", "GraphParticleFilter", "Estimate",
           "FixUpdate", "chi2_2_quantile"]
