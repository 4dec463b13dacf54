"""Built-in systems. Each is one module plus ``models_xml/<name>.xml``, registered through the
``trajmoe.systems`` entry point in our own pyproject, exactly as a plugin would be."""
