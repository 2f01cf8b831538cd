# 48 spheres (paper Sec. 2: 6 per finger, 8 on the thumb, 16 on the palm), refitted to the LibHand
# polygon mesh retargeted onto configs/hand/hand.urdf by `python -m torchhand.synth.fit_spheres`
# (Adam, 600 steps, starting from the calibrate.py defaults; names, links and order unchanged):
# offsets (link frame) and radii minimise the squared distance of mesh vertices (forearm stub
# excluded) to the sphere-union surface (double weight where a sphere pokes through the skin), plus
# a penalty keeping each sphere inside the skin and one keeping adjacent fingers' spheres apart in
# the open hand; radii within [0.6, 1.6] x their defaults.  Fitted over two rest poses, the open
# hand (theta = 0) and LibHand's bind pose.  |vertex to union surface| before -> after:
# open hand (theta = 0): mean 2.54 -> 1.11 mm, 95th percentile 8.37 -> 3.27 mm, max adjacent-finger overlap 0.00 -> 0.01 mm
# LibHand bind pose (theta0): mean 1.99 -> 0.88 mm, 95th percentile 5.28 -> 2.36 mm, max adjacent-finger overlap 0.00 -> 0.00 mm
# offset: sphere centre in its link's frame (mm, scale 1); radius: mm at scale 1.
# The LibHand 3D Hand Model by Marin Saric is licensed under CC BY 3.0 (torchhand/assets/libhand).
spheres:
- name: palm_0_index
  link: palm
  offset: [18.439, -54.953, -3.051]
  radius: 12.943
- name: palm_0_middle
  link: palm
  offset: [1.277, -63.82, 0.795]
  radius: 10.892
- name: palm_0_ring
  link: palm
  offset: [-23.381, -56.057, -2.751]
  radius: 9.241
- name: palm_0_little
  link: palm
  offset: [-38.581, -47.865, -5.543]
  radius: 8.333
- name: palm_1_index
  link: palm
  offset: [24.406, -40.768, -3.655]
  radius: 6.6
- name: palm_1_middle
  link: palm
  offset: [8.699, -41.942, -4.484]
  radius: 15.555
- name: palm_1_ring
  link: palm
  offset: [-11.68, -45.891, -1.321]
  radius: 10.456
- name: palm_1_little
  link: palm
  offset: [-31.43, -37.561, -5.795]
  radius: 10.802
- name: palm_2_index
  link: palm
  offset: [14.744, -21.358, -6.241]
  radius: 10.606
- name: palm_2_middle
  link: palm
  offset: [-1.986, -26.208, -3.463]
  radius: 14.141
- name: palm_2_ring
  link: palm
  offset: [-17.68, -27.533, -5.017]
  radius: 13.459
- name: palm_2_little
  link: palm
  offset: [-26.254, -26.069, -5.195]
  radius: 10.355
- name: palm_3_index
  link: palm
  offset: [15.202, -6.111, -5.925]
  radius: 11.442
- name: palm_3_middle
  link: palm
  offset: [3.823, -7.093, -3.327]
  radius: 14.267
- name: palm_3_ring
  link: palm
  offset: [-10.105, -9.371, -2.344]
  radius: 12.752
- name: palm_3_little
  link: palm
  offset: [-20.321, -10.147, -2.355]
  radius: 10.29
- name: index_proximal_0
  link: index_proximal
  offset: [-0.396, -7.024, 0.503]
  radius: 10.365
- name: index_proximal_1
  link: index_proximal
  offset: [-0.629, -20.799, 0.117]
  radius: 8.493
- name: index_middle_0
  link: index_middle
  offset: [-1.171, -3.771, -0.19]
  radius: 7.165
- name: index_middle_1
  link: index_middle
  offset: [-1.507, -14.831, -0.835]
  radius: 6.946
- name: index_distal_0
  link: index_distal
  offset: [-1.333, -4.806, -0.169]
  radius: 5.915
- name: index_distal_1
  link: index_distal
  offset: [-0.138, -12.673, -0.522]
  radius: 4.801
- name: middle_proximal_0
  link: middle_proximal
  offset: [-0.77, -9.496, 0.534]
  radius: 9.331
- name: middle_proximal_1
  link: middle_proximal
  offset: [-1.632, -22.303, 0.62]
  radius: 8.231
- name: middle_middle_0
  link: middle_middle
  offset: [-2.111, 0.055, -0.698]
  radius: 7.573
- name: middle_middle_1
  link: middle_middle
  offset: [-1.792, -11.448, 0.643]
  radius: 7.154
- name: middle_distal_0
  link: middle_distal
  offset: [-1.374, -0.649, 0.642]
  radius: 6.198
- name: middle_distal_1
  link: middle_distal
  offset: [-0.887, -12.536, 1.494]
  radius: 5.399
- name: ring_proximal_0
  link: ring_proximal
  offset: [0.307, -7.081, -4.724]
  radius: 8.774
- name: ring_proximal_1
  link: ring_proximal
  offset: [1.142, -18.507, -0.514]
  radius: 7.894
- name: ring_middle_0
  link: ring_middle
  offset: [0.095, 0.804, 1.755]
  radius: 7.343
- name: ring_middle_1
  link: ring_middle
  offset: [-0.176, -11.578, 1.37]
  radius: 6.668
- name: ring_distal_0
  link: ring_distal
  offset: [-0.502, -3.117, 1.465]
  radius: 5.816
- name: ring_distal_1
  link: ring_distal
  offset: [0.352, -11.909, -0.324]
  radius: 5.158
- name: little_proximal_0
  link: little_proximal
  offset: [-0.303, -1.338, -4.46]
  radius: 8.817
- name: little_proximal_1
  link: little_proximal
  offset: [0.48, -11.986, -1.949]
  radius: 7.196
- name: little_middle_0
  link: little_middle
  offset: [-0.487, 1.123, -2.193]
  radius: 6.461
- name: little_middle_1
  link: little_middle
  offset: [-1.302, -7.202, -2.554]
  radius: 5.565
- name: little_distal_0
  link: little_distal
  offset: [-0.691, -2.632, -1.761]
  radius: 4.822
- name: little_distal_1
  link: little_distal
  offset: [0.522, -8.951, -0.405]
  radius: 4.226
- name: thumb_proximal_0
  link: thumb_proximal
  offset: [-3.495, -22.015, -15.349]
  radius: 10.777
- name: thumb_proximal_1
  link: thumb_proximal
  offset: [-7.094, -37.297, 0.256]
  radius: 16.492
- name: thumb_proximal_2
  link: thumb_proximal
  offset: [-4.568, -49.197, -4.278]
  radius: 14.842
- name: thumb_middle_0
  link: thumb_middle
  offset: [-0.793, -2.74, -0.81]
  radius: 5.7
- name: thumb_middle_1
  link: thumb_middle
  offset: [-0.878, -7.11, -1.866]
  radius: 8.547
- name: thumb_middle_2
  link: thumb_middle
  offset: [0.527, -16.047, -2.47]
  radius: 7.94
- name: thumb_distal_0
  link: thumb_distal
  offset: [1.514, -6.453, -3.278]
  radius: 7.24
- name: thumb_distal_1
  link: thumb_distal
  offset: [2.127, -14.398, -1.123]
  radius: 4.969
