"""Speech: audio (`audio`), phone sets (`phonemes`), eSpeak NG (`espeak`), label files
(`labels`), voice activity (`voice`), pronunciations (`lexicon`), pocketsphinx (`recogniser`),
alignment (`alignment`), viseme inventories (`visemes`), the timeline (`timeline`) and mouth
cues (`cues`)."""
