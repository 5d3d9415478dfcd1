"""Vision-language and mask backends behind two small interfaces (see base.py). Nothing here touches files
other than the model files a backend is pointed at, and nothing knows about the CLI."""
