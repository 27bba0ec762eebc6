# The DeFM pretraining mixture: the 18 sources of Table I of the paper ("Overview of depth pretraining dataset
# collection"), 60.35 M depth images in all (the table rounds the total to 60.4 M).
#
# Format: the streaming loader's mixture (issue 4). `weight` is proportional to the source's size (weight = size
# in millions of images), so one epoch of `epoch_samples` draws sees each source about as often as the paper's
# collection holds it. `path` is the set directory a conversion writes (`defm-data convert <converter> ...
# --out shards/<name>`); the converter for each source is named in the comment beside it.
# `type` and `domain` are Table I's columns; `size_m` its "Size (M)".
name: defm-60m
description: DeFM pretraining mixture, Table I (18 sources, 60.35 M images), weights proportional to size
root: ..                   # relative paths resolve against the repository root (edit to where the sets live)
seed: 0
epoch_samples: 60350000    # one epoch = the collection's size; quotas = each source's size
sources:
  # MDE: depth predicted from RGB with an off-the-shelf monocular depth estimator (the MDE converter, issue 9)
  - {name: imagenet21k, path: shards/imagenet21k, weight: 14.0, type: mde, domain: [objects], size_m: 14.0}
  - {name: sa1b, path: shards/sa1b, weight: 11.0, type: mde, domain: [objects, indoor, outdoor], size_m: 11.0}
  # synthetic
  - {name: replica, path: shards/replica, weight: 0.3, type: synthetic, domain: [indoor], size_m: 0.3}  # replica (NICE-SLAM renders) or habitat
  - {name: hypersim, path: shards/hypersim, weight: 0.07, type: synthetic, domain: [indoor], size_m: 0.07}  # hypersim --camera-params
  - {name: metagraspnet, path: shards/metagraspnet, weight: 0.3, type: synthetic, domain: [manipulation], size_m: 0.3}  # metagraspnet
  - {name: tartanground, path: shards/tartanground, weight: 5.6, type: synthetic, domain: [indoor, outdoor], size_m: 5.6}  # tartanground
  - {name: tartanair, path: shards/tartanair, weight: 5.8, type: synthetic, domain: [indoor, outdoor], size_m: 5.8}  # tartanair (v1) and/or tartanair2
  - {name: shift, path: shards/shift, weight: 0.9, type: synthetic, domain: [autonomous_driving], size_m: 0.9}  # shift
  # real (HM3D is listed as real in Table I: scanned real buildings, rendered with habitat-sim)
  - {name: taskonomy, path: shards/taskonomy, weight: 4.0, type: real, domain: [indoor], size_m: 4.0}  # taskonomy
  - {name: hm3d, path: shards/hm3d, weight: 11.0, type: real, domain: [indoor], size_m: 11.0}  # habitat
  - {name: arkitscenes, path: shards/arkitscenes, weight: 3.0, type: real, domain: [indoor], size_m: 3.0}  # arkitscenes
  - {name: scannet, path: shards/scannet, weight: 0.4, type: real, domain: [indoor], size_m: 0.4}  # scannet
  - {name: graspnet1b, path: shards/graspnet1b, weight: 0.1, type: real, domain: [manipulation], size_m: 0.1}  # graspnet
  - {name: sun3d, path: shards/sun3d, weight: 0.5, type: real, domain: [indoor], size_m: 0.5}  # sun3d
  - {name: droid, path: shards/droid, weight: 2.8, type: real, domain: [manipulation], size_m: 2.8}  # droid
  - {name: grandtour, path: shards/grandtour, weight: 0.2, type: real, domain: [indoor, outdoor], size_m: 0.2}  # grandtour (+ bag converter)
  - {name: diml, path: shards/diml, weight: 0.2, type: real, domain: [outdoor], size_m: 0.2}  # diml
  - {name: drivingstereo, path: shards/drivingstereo, weight: 0.18, type: real, domain: [autonomous_driving], size_m: 0.18}  # drivingstereo
