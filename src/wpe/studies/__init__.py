"""World-model studies: experiments that train world models and score them, and training's validation."""
