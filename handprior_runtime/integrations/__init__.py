"""Bridges to the tools motion already flows through: the VMC protocol (OSC over
UDP, VTuber and virtual-production apps). The Blender add-on lives in
clients/blender/ and the browser viewer in handprior_server's static files."""
