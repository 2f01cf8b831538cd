# 48 spheres (paper Sec. 2: 6 per finger, 8 on the thumb, 16 on the palm), refitted to the LibHand
# polygon mesh retargeted onto configs/hand/hand.urdf by `python -m torchhand.synth.fit_spheres`
# (Adam, 600 steps, starting from the calibrate.py defaults; names, links and order unchanged):
# offsets (link frame) and radii minimise the squared distance of mesh vertices (forearm stub
# excluded) to the sphere-union surface (double weight where a sphere pokes through the skin), plus
# a penalty keeping each sphere inside the skin and one keeping adjacent fingers' spheres apart in
# both rest poses; radii within [0.6, 1.6] x their defaults.  Fitted over two rest poses, the open
# hand (theta = 0) and LibHand's bind pose, and over the visible points of 40 rendered views
# of random articulations (the tracker's point term).  |vertex to union surface| before -> after:
# open hand (theta = 0): mean 2.54 -> 1.02 mm, 95th percentile 8.37 -> 3.01 mm, max adjacent-finger overlap 0.00 -> 0.07 mm
# LibHand bind pose (theta0): mean 1.99 -> 0.84 mm, 95th percentile 5.28 -> 2.31 mm, max adjacent-finger overlap 0.00 -> 2.59 mm
# visible points of the 40 views: RMS 4.70 -> 2.23 mm
# offset: sphere centre in its link's frame (mm, scale 1); radius: mm at scale 1.
# The LibHand 3D Hand Model by Marin Saric is licensed under CC BY 3.0 (torchhand/assets/libhand).
spheres:
- name: palm_0_index
  link: palm
  offset: [13.38, -44.685, -6.531]
  radius: 16.0
- name: palm_0_middle
  link: palm
  offset: [1.69, -63.286, 0.734]
  radius: 11.226
- name: palm_0_ring
  link: palm
  offset: [-22.668, -54.11, -2.414]
  radius: 9.804
- name: palm_0_little
  link: palm
  offset: [-38.103, -47.862, -5.42]
  radius: 8.818
- name: palm_1_index
  link: palm
  offset: [18.414, -32.394, -6.494]
  radius: 9.32
- name: palm_1_middle
  link: palm
  offset: [2.194, -37.491, -2.851]
  radius: 13.974
- name: palm_1_ring
  link: palm
  offset: [-11.215, -46.541, -1.304]
  radius: 10.581
- name: palm_1_little
  link: palm
  offset: [-31.361, -37.059, -5.87]
  radius: 11.107
- name: palm_2_index
  link: palm
  offset: [14.157, -17.246, -8.289]
  radius: 12.547
- name: palm_2_middle
  link: palm
  offset: [7.42, -24.29, -3.878]
  radius: 11.742
- name: palm_2_ring
  link: palm
  offset: [-3.588, -22.907, -3.925]
  radius: 14.412
- name: palm_2_little
  link: palm
  offset: [-20.678, -27.837, -5.413]
  radius: 13.981
- name: palm_3_index
  link: palm
  offset: [15.637, -3.571, -5.626]
  radius: 11.156
- name: palm_3_middle
  link: palm
  offset: [4.178, -6.471, -3.353]
  radius: 14.403
- name: palm_3_ring
  link: palm
  offset: [-9.613, -7.662, -2.169]
  radius: 12.905
- name: palm_3_little
  link: palm
  offset: [-19.823, -10.204, -2.419]
  radius: 10.698
- name: index_proximal_0
  link: index_proximal
  offset: [-0.235, -0.839, 0.296]
  radius: 12.077
- name: index_proximal_1
  link: index_proximal
  offset: [-0.463, -19.333, 0.516]
  radius: 8.702
- name: index_middle_0
  link: index_middle
  offset: [-1.164, -2.456, -0.22]
  radius: 7.434
- name: index_middle_1
  link: index_middle
  offset: [-1.436, -14.292, -0.783]
  radius: 7.16
- name: index_distal_0
  link: index_distal
  offset: [-1.39, -4.496, -0.159]
  radius: 6.026
- name: index_distal_1
  link: index_distal
  offset: [-0.181, -12.544, -0.555]
  radius: 5.012
- name: middle_proximal_0
  link: middle_proximal
  offset: [-0.678, -8.945, 0.55]
  radius: 9.628
- name: middle_proximal_1
  link: middle_proximal
  offset: [-1.629, -22.295, 0.649]
  radius: 8.348
- name: middle_middle_0
  link: middle_middle
  offset: [-2.096, -0.231, -0.676]
  radius: 7.616
- name: middle_middle_1
  link: middle_middle
  offset: [-1.783, -11.836, 0.664]
  radius: 7.189
- name: middle_distal_0
  link: middle_distal
  offset: [-1.358, -0.824, 0.632]
  radius: 6.251
- name: middle_distal_1
  link: middle_distal
  offset: [-0.845, -12.579, 1.512]
  radius: 5.477
- name: ring_proximal_0
  link: ring_proximal
  offset: [-0.182, -5.725, -5.24]
  radius: 8.954
- name: ring_proximal_1
  link: ring_proximal
  offset: [1.107, -17.87, -0.522]
  radius: 8.063
- name: ring_middle_0
  link: ring_middle
  offset: [0.106, 1.321, 1.591]
  radius: 7.411
- name: ring_middle_1
  link: ring_middle
  offset: [-0.168, -10.871, 1.415]
  radius: 6.8
- name: ring_distal_0
  link: ring_distal
  offset: [-0.388, -2.404, 1.467]
  radius: 5.966
- name: ring_distal_1
  link: ring_distal
  offset: [0.339, -11.805, -0.313]
  radius: 5.225
- name: little_proximal_0
  link: little_proximal
  offset: [0.305, -1.26, -4.528]
  radius: 9.189
- name: little_proximal_1
  link: little_proximal
  offset: [0.472, -12.221, -1.977]
  radius: 7.272
- name: little_middle_0
  link: little_middle
  offset: [-0.512, 0.835, -2.175]
  radius: 6.442
- name: little_middle_1
  link: little_middle
  offset: [-1.302, -7.21, -2.559]
  radius: 5.603
- name: little_distal_0
  link: little_distal
  offset: [-0.718, -2.575, -1.786]
  radius: 4.86
- name: little_distal_1
  link: little_distal
  offset: [0.509, -8.848, -0.461]
  radius: 4.295
- name: thumb_proximal_0
  link: thumb_proximal
  offset: [-2.663, -20.395, -17.23]
  radius: 10.368
- name: thumb_proximal_1
  link: thumb_proximal
  offset: [-4.11, -39.191, 1.726]
  radius: 14.442
- name: thumb_proximal_2
  link: thumb_proximal
  offset: [-13.752, -43.858, -9.132]
  radius: 15.575
- name: thumb_middle_0
  link: thumb_middle
  offset: [-1.114, -2.441, -1.134]
  radius: 5.7
- name: thumb_middle_1
  link: thumb_middle
  offset: [-3.281, 5.145, -4.373]
  radius: 13.945
- name: thumb_middle_2
  link: thumb_middle
  offset: [0.244, -13.278, -2.507]
  radius: 8.491
- name: thumb_distal_0
  link: thumb_distal
  offset: [1.448, -5.676, -3.18]
  radius: 7.538
- name: thumb_distal_1
  link: thumb_distal
  offset: [2.261, -14.252, -1.225]
  radius: 5.193
