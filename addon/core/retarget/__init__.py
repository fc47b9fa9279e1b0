"""Retarget: the actor's capture onto the character's face. The neutral pose and head stabilization
(stabilize), the fit of the neutral markers onto the mesh (align), 2D tracks lifted onto the face
(project2d) and the character/actor proportions (proportions). Out come face-local marker positions."""
