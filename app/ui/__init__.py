"""The browser: viser viewer (scene, GUI panels), cue logic (guidance) and Web Audio/speech."""
