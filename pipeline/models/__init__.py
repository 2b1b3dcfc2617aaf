"""Neural-network models the pipeline runs, and how they are obtained.

``registry`` builds the default person-segmentation model (MediaPipe Selfie
Segmentation, Apache-2.0: see NOTICE-mediapipe.txt) into the user's cache with
``tflite_to_onnx``, the project's own TFLite→ONNX converter.
"""
